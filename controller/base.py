"""The interface every controller implements (offline, and later on the CAN bus).

A controller may declare the actuator it is designed for as a class attribute ``actuator``:
``"semi-active"`` (the default when absent: every passive and semi-active controller) or
``"active"`` (an ideal force actuator, plant.damper's ``dampers="active"``: offline reference
rows only; the controller daemon refuses such controllers). ``actuator_of`` reads it.
``offline_only`` is the daemon's whole rule for what it refuses to run (an active actuator, a
preview oracle).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from plant.state import Measurement

SEMI_ACTIVE = "semi-active"
ACTIVE = "active"
ACTUATORS = (SEMI_ACTIVE, ACTIVE)


def actuator_of(controller: object) -> str:
    """The actuator ``controller`` declares in its ``actuator`` attribute.

    Args:
        controller: a controller instance or class (no attribute: 'semi-active').

    Returns:
        'semi-active' or 'active'; ValueError for any other declared value.
    """
    actuator = getattr(controller, "actuator", SEMI_ACTIVE)
    if actuator not in ACTUATORS:
        name = getattr(controller, "name", type(controller).__name__)
        raise ValueError(f"controller {name!r}: actuator must be one of {ACTUATORS}, got "
                         f"{actuator!r}")
    return actuator


@runtime_checkable
class Controller(Protocol):
    """Given the measured state at time t, return four damper force demands.

    ``command`` returns a (4,) float array in N (FL, FR, RL, RR, positive = expanding). It is a
    demand: the semi-active damper saturates it onto its passivity region. ``reset`` clears any
    internal state before a new run.
    """

    name: str

    def reset(self) -> None:
        """Clear any internal state before a new run."""
        ...

    def command(self, meas: Measurement) -> np.ndarray:
        """The damper force demands for the measured state ``meas``.

        Returns:
            (4,) N, FL FR RL RR, positive = expanding: a demand, which the semi-active damper
            saturates onto its passivity region.
        """
        ...


def offline_reason(name: str, active: bool, oracle: bool) -> str:
    """The refusal text for controller ``name`` (active actuator / preview oracle), else ''."""
    if active:
        return (f"{name!r} is an active-only controller (an ideal force actuator, offline "
                f"reference rows only: truck-hil evaluate); the daemon drives semi-active "
                f"dampers, choose a semi-active controller")
    if oracle:
        return (f"{name!r} reads the true road ahead (a preview oracle, the semi-active bound: "
                f"offline reference rows only, truck-hil evaluate); no sensor on a truck "
                f"measures it, choose mpc-preview (the preview sensor's RoadPreview frames) or "
                f"mpc-preview-wheelbase")
    return ""


def reads_oracle(controller: object) -> bool:
    """A factory's ``preview_oracle`` or an instance's ``preview_sensor.oracle``."""
    sensor = getattr(controller, "preview_sensor", None)
    return bool(getattr(controller, "preview_oracle", False) or getattr(sensor, "oracle", False))


def offline_only(controller: object, name: str | None = None) -> str:
    """Why ``controller`` runs only offline: the one rule the daemon applies.

    The daemon applies it at config load by name (controller.registry.registered_offline_only)
    and to what
    its solver built. Offline only: an active actuator (an ideal force source; no damper of the
    truck is one), or a preview that reads the true road ahead (an oracle: no sensor on a truck
    measures it).

    Args:
        controller: a controller instance or class.
        name: the name the reason quotes (default: the controller's).

    Returns:
        The reason, or '' if the truck can run it.
    """
    name = name if name is not None else getattr(controller, "name", type(controller).__name__)
    return offline_reason(name, actuator_of(controller) == ACTIVE, reads_oracle(controller))
