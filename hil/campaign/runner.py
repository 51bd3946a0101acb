"""One campaign run, in this process or as a Dask task: the truck, the load case, the controller.

``simulate(run)`` builds the truck from the parameter text the RunSpec carries (so a worker on
another machine needs the project installed, not the files), the load case, the controller (and
the state estimator for estimator 'kalman') and runs ``hil.offline.run_closed_loop``: the
Trajectory. ``execute_run(run)`` is the Dask task: simulate, ``hil.metrics.compute_metrics``,
one row; a run that raises becomes a row with status 'error' and the message.
``run_in_process(runs)`` runs them one after another in this process and keeps each run's
metrics and Trajectory (``truck-hil simulate`` and ``evaluate`` on one road: their plots and the
estimation error need the trajectories); ``run_serial(runs)`` gives the rows only (the bench's
bare loop).

Each process keeps the parameter files it parsed, keyed by their text (TruckParams is a frozen
dataclass of floats): PyYAML parses the truck file in ~30 ms, and a controller run needed it
twice (the plant's truck and the controllers' default design model, passed explicitly here).

``warm_up(runs)`` imports what the runs need (hil.metrics pulls in scipy.signal and scipy.stats,
~1 s of CPU) and builds each of their controllers once (their lazy imports, the design's first
scipy calls); the engine's Dask workers call it before their first task
(hil/campaign/warmup.py).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import os
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from dbc.timing import ACTUATION_DELAY, CYCLE
from hil.campaign.spec import MPC_DEFAULT_PRESET, MPC_FAMILY, PASSIVE, ParamsFile, RunSpec
from hil.campaign.table import flatten_metrics

DT_CTRL = CYCLE  # s, controller period (thesis Ts)
TAU_C = ACTUATION_DELAY  # s, tau_c: the wire's actuation delay (dbc/timing.py)


class RunInputError(ValueError):
    """A run's load case or controller refused its inputs; the message names which."""


@dataclass(frozen=True)
class Backend:
    """What a run calls: ``run_closed_loop(params, excitation, controller, *, dampers, dt_ctrl,
    tau_c, [seed, state_source])`` (hil.offline) and ``make_controller(name, params,
    design_params)`` (controller.registry). Tests put fakes here."""

    run_closed_loop: Callable[..., Any]
    make_controller: Callable[..., Any]



@functools.cache
def project_version() -> str:
    """``git describe --always --dirty`` of the project checkout, else the package version."""
    root = Path(__file__).resolve().parents[2]
    try:
        res = subprocess.run(["git", "-C", str(root), "describe", "--always", "--dirty",
                              "--tags"], capture_output=True, text=True, timeout=10)
        if res.returncode == 0 and res.stdout.strip():
            return res.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("truck-hil")
    except PackageNotFoundError:
        return "unknown"


def real_backend() -> Backend:
    """hil.offline's closed loop and controller.registry's factories."""
    from controller.registry import make_controller
    from hil.offline import run_closed_loop

    return Backend(run_closed_loop, make_controller)


@functools.cache
def default_params() -> Any:
    """The loaded truck of plant/params (parsed once per process)."""
    from plant.params import load_params

    return load_params()


@functools.lru_cache(maxsize=32)
def _parsed(text: str, name: str) -> Any:
    import yaml

    from plant.params.loader import params_from_dict

    return params_from_dict(yaml.safe_load(text), name)


def params_of(pf: ParamsFile) -> Any:
    """TruckParams of a spec's parameter file (the loaded truck for None), parsed once per
    process."""
    return default_params() if pf.text is None else _parsed(pf.text, pf.name or "params")


def build_controller(run: RunSpec, params: Any, design: Any = None,
                     make: Callable[..., Any] | None = None) -> Any:
    """The run's controller from the registry, with its options, design model and weights.

    design: the design model's TruckParams (default: the run's design_params file, else the
    loaded truck, the controllers' own default). make: controller.registry.make_controller.
    """
    from controller.registry import C_CONTROLLERS, make_controller

    if make is None:
        make = make_controller
    c = run.controller
    if design is None:
        design = params_of(run.design_params)
    spec: Any = dict(c.options) if c.options else design
    if c.name in MPC_FAMILY and (c.options or c.weights):
        spec = {**c.options, "design_params": design}
        if c.weights:
            from controller.mpc.settings import PRESETS

            base = PRESETS[spec.get("preset", MPC_DEFAULT_PRESET.get(c.name, "tuned"))]
            w: dict[str, Any] = {k: tuple(float(x) for x in v) if isinstance(v, list)
                                 else float(v) for k, v in c.weights.items()}
            spec["settings"] = replace(base, weights=replace(base.weights, **w))
    if c.name in C_CONTROLLERS:
        with _build_lock():
            return make(c.name, params, spec)
    return make(c.name, params, spec)


@contextlib.contextmanager
def _build_lock() -> Iterator[None]:
    """One C build at a time on this machine: the workers share the codegen cache in the temp
    directory (controller/codegen/ctypes_controller.cached_build), which has no lock of its own."""
    path = Path(tempfile.gettempdir()) / "truck-hil-campaign-codegen.lock"
    with open(path, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def simulate(run: RunSpec, backend: Backend | None = None, params: Any = None,
             design: Any = None) -> Any:
    """The run's Trajectory (scenario and controller set on it).

    params, design: the plant's and the design model's TruckParams when the caller has them
    already (must be what run.params / run.design_params name); default: parsed from the run.
    RunInputError for a load case or a controller that refuses its inputs.
    """
    from controller.base import actuator_of
    from hil.offline import PLANT_DT
    from plant.scenarios import build_scenario

    be = backend or real_backend()
    params = params_of(run.params) if params is None else params
    try:
        exc = build_scenario(run.scenario, params, PLANT_DT, road_class=run.road_class or "B",
                             speed_kmh=run.speed, seed=run.seed or 0, duration=run.duration)
    except ValueError as err:
        raise RunInputError(str(err)) from err
    name = run.controller.name
    try:
        ctrl = (be.make_controller(PASSIVE, params) if name == PASSIVE
                else build_controller(run, params, design, be.make_controller))
    except (KeyError, ValueError) as err:
        raise RunInputError(f"controller {name!r}: {err}") from err
    kw: dict[str, Any] = {}
    if run.estimator == "kalman" and name != PASSIVE:
        from controller.estimation.source import EstimatedStateSource

        est_design = design if design is not None else (
            None if run.design_params.text is None else params_of(run.design_params))
        sensor_seed = run.sensor_seed if run.sensor_seed is not None else run.seed or 0
        kw["state_source"] = EstimatedStateSource(params, design=est_design, seed=sensor_seed)
    if run.seed is not None and callable(getattr(ctrl, "seed", None)):
        kw["seed"] = run.seed  # a stochastic controller draws from the road's seed
    # the passive truck, else the damper the controller declares (active-lq: active)
    dampers = "passive" if name == PASSIVE else actuator_of(ctrl)
    tr = be.run_closed_loop(params, exc, ctrl, dampers=dampers, dt_ctrl=DT_CTRL, tau_c=TAU_C,
                            **kw)
    tr.scenario, tr.controller = run.scenario, name
    return tr


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return f"{socket.gethostname()}:{os.getpid()}"


def base_row(run: RunSpec, campaign: str, version: str) -> dict[str, Any]:
    """The axis columns of a run's row (no metrics)."""
    c = run.controller
    label = c.label if run.estimator == "none" else f"{c.label} [{run.estimator}]"
    return {"key": run.key, "reference_key": run.reference().key, "campaign": campaign,
            "controller": c.name, "label": label,
            "options": json.dumps(c.options, sort_keys=True),
            "weights": json.dumps(c.weights, sort_keys=True), "scenario": run.scenario,
            "seed": run.seed, "road_class": run.road_class, "speed_kmh": run.speed,
            "run_duration": run.duration, "params": run.params.name,
            "params_sha256": run.params.sha256, "design_params": run.design_params.name,
            "design_params_sha256": run.design_params.sha256, "version": version}


@dataclass
class InProcessRun:
    """A run done in this process: its row, its metrics (compute_metrics' dict) and its
    Trajectory."""

    run: RunSpec
    row: dict[str, Any]
    metrics: dict[str, Any]
    trajectory: Any


def _measure(run: RunSpec, campaign: str, version: str, backend: Backend | None,
             params: Any, design: Any) -> InProcessRun:
    from hil.metrics import compute_metrics

    row = base_row(run, campaign, version)
    t0 = time.perf_counter()
    tr = simulate(run, backend, params, design)
    metrics = compute_metrics(tr)
    row.update(flatten_metrics(metrics))
    row.update(status="ok", error=None, wall_time_s=time.perf_counter() - t0,
               worker=_worker_name())
    return InProcessRun(run, row, metrics, tr)


def execute_run(run: RunSpec, campaign: str = "", version: str = "") -> dict[str, Any]:
    """Run one simulation and return its row (status 'error' with the message if it raises)."""
    t0 = time.perf_counter()
    try:
        return _measure(run, campaign, version, None, None, None).row
    except Exception as err:  # noqa: BLE001 - the row records any failure of the run
        row = base_row(run, campaign, version)
        row.update(status="error", error=f"{type(err).__name__}: {err}",
                   wall_time_s=time.perf_counter() - t0, worker=_worker_name())
        return row


def run_in_process(runs: Sequence[RunSpec], campaign: str = "", *,
                   backend: Backend | None = None, params: Any = None, design: Any = None,
                   before: Callable[[RunSpec], None] | None = None,
                   after: Callable[[InProcessRun], None] | None = None) -> list[InProcessRun]:
    """The runs one after another in this process, errors raised (RunInputError for bad
    input). params, design: simulate's (the truck already loaded); design is for the
    controllers only. before(run) / after(done): called around each run (progress)."""
    version = project_version()
    out = []
    for run in runs:
        if before is not None:
            before(run)
        done = _measure(run, campaign, version, backend, params,
                        None if run.is_reference else design)
        out.append(done)
        if after is not None:
            after(done)
    return out


def run_serial(runs: Sequence[RunSpec], campaign: str = "") -> list[dict[str, Any]]:
    """The same runs in this process one after another, as the engine's rows (the bare loop
    the engine is measured against; a failed run is a row with status 'error')."""
    version = project_version()
    return [execute_run(r, campaign, version) for r in runs]


def warm_up(runs: Sequence[RunSpec]) -> float:
    """Import what ``runs`` need and build their controllers (give one run per controller);
    returns the seconds it took. Best effort: a controller that fails here fails in its run,
    with its row."""
    t0 = time.perf_counter()
    import hil.metrics  # noqa: F401 - scipy.signal / scipy.stats
    import hil.offline  # noqa: F401
    import plant.scenarios  # noqa: F401

    for r in runs:
        with contextlib.suppress(Exception):
            simulate_inputs(r)
    return time.perf_counter() - t0


def simulate_inputs(run: RunSpec) -> tuple[Any, Any]:
    """The run's truck and controller (None for the passive truck), built as simulate builds
    them, without running the loop (the warm-up)."""
    params = params_of(run.params)
    if run.is_reference:
        return params, None
    return params, build_controller(run, params)
