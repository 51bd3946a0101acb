"""Baseline semi-active controllers (thesis Section 1.1.6): skyhook, groundhook, hybrid
skyhook-groundhook, clipped LQ and Savaresi's mixed skyhook-ADD, all behind the Controller
protocol of controller/base.py. Laws, sources and tuned gains: docs/baselines.md. Plus one
reference that is not semi-active: active LQ (the clipped LQ's design, unclipped, for an ideal
force actuator: the physical headroom of issue 17; offline only).

``make(name, params, design)`` builds one by its registry name (imported lazily, so the
registry does not pay for scipy's Riccati solver or the MPC weights unless asked).
"""

from __future__ import annotations

import importlib
from typing import Any

BASELINES: dict[str, tuple[str, str]] = {  # registry name -> (module, factory)
    "skyhook": ("skyhook", "make_skyhook"),
    "groundhook": ("groundhook", "make_groundhook"),
    "hybrid": ("hybrid", "make_hybrid"),
    "clipped-lq": ("clipped_lq", "make_clipped_lq"),
    "sh-add": ("sh_add", "make_sh_add"),
    "active-lq": ("active_lq", "make_active_lq"),
}


def _entry(name: str) -> tuple[str, str]:
    """(module, factory) of baseline ``name``; ValueError naming the known ones if unknown."""
    try:
        return BASELINES[name]
    except KeyError:
        raise ValueError(f"unknown baseline {name!r} (known: {', '.join(BASELINES)})") from None


def actuator(name: str) -> str:
    """The actuator baseline ``name`` is designed for, without building it: its module's
    ACTUATOR ('semi-active' when the module has none; controller/base.py).

    Raises:
        ValueError: name is not a baseline.
    """
    from controller.base import SEMI_ACTIVE

    module, _ = _entry(name)
    return getattr(importlib.import_module(f"controller.baselines.{module}"), "ACTUATOR",
                   SEMI_ACTIVE)


def make(name: str, params: Any, design: Any = None) -> Any:
    """Build baseline ``name`` for truck ``params``.

    Args:
        design: the registry's design_params: a TruckParams to design from, the baseline's
            option dict, or None.

    Raises:
        ValueError: name is not a baseline.
    """
    module, factory = _entry(name)
    mod = importlib.import_module(f"controller.baselines.{module}")
    return getattr(mod, factory)(params, design)
