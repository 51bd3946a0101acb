"""The interface every controller implements (offline, and later on the CAN bus).

A controller may declare the actuator it is designed for as a class attribute ``actuator``:
``"semi-active"`` (the default when absent: every passive and semi-active controller) or
``"active"`` (an ideal force actuator, plant.damper's ``dampers="active"``: offline reference
rows only; the controller daemon refuses such controllers). ``actuator_of`` reads it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from plant.state import Measurement

SEMI_ACTIVE = "semi-active"
ACTIVE = "active"
ACTUATORS = (SEMI_ACTIVE, ACTIVE)


def actuator_of(controller: object) -> str:
    """The actuator ``controller`` (an instance or class) declares: 'semi-active' or 'active'
    (ValueError for anything else)."""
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

    def reset(self) -> None: ...

    def command(self, meas: Measurement) -> np.ndarray: ...


def registered_actuator(name: str) -> str:
    """The actuator registry controller ``name`` declares, without building it: its factory's
    ``actuator`` attribute, a baseline's module ACTUATOR (controller/baselines), else
    'semi-active' (also for a name that is not registered: the registry refuses it)."""
    from controller.baselines import BASELINES, actuator
    from controller.registry import CONTROLLERS

    factory = CONTROLLERS.get(name)
    if factory is None:
        return SEMI_ACTIVE
    if hasattr(factory, "actuator"):
        return actuator_of(factory)
    return actuator(name) if name in BASELINES else SEMI_ACTIVE
