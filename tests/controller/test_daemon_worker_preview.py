"""The solver executors carry Measurement.preview to the controller bit for bit
(controller/daemon/worker/pipe.py: RequestEncoder / RequestDecoder over the solver process's pipe,
the RoadPreview object itself to a solver thread or the inline call), and the daemon runs
mpc-preview with it; mpc-oracle is refused (controller.base.offline_only)."""

from __future__ import annotations

import time
import zlib

import numpy as np
import pytest

from controller.daemon.config import ConfigError, config_from_dict
from controller.daemon.main import main as daemon_main
from controller.daemon.worker import (
    PREVIEW_POINTS,
    REQUEST_BYTES,
    InlineWorker,
    RequestDecoder,
    RequestEncoder,
    SolverWorker,
    ThreadWorker,
    WorkerSpec,
    build_controller,
)
from controller.registry import CONTROLLERS, make_controller, registered_offline_only
from dbc.preview import MAX_POINTS
from plant.params import load_params
from plant.preview import RoadPreview
from plant.state import Measurement

P = load_params()
RNG = np.random.default_rng(17)


def fingerprint(pv: RoadPreview | None) -> tuple[float, float, float, float]:
    """Four exact floats that change with any bit of the profile: the CRC-32 of its heights'
    bytes and shape, its date, its spacing, its validity (-1 for no preview)."""
    if pv is None:
        return (-1.0, 0.0, 0.0, -1.0)
    h = np.ascontiguousarray(pv.heights, dtype=float)
    crc = zlib.crc32(h.tobytes() + bytes(h.shape))
    return (float(crc), float(pv.t), float(pv.ds), float(pv.valid))


class PreviewProbe:
    """Answers each state with the fingerprint of the preview it received."""

    name = "preview-probe"

    def reset(self) -> None:
        pass

    def command(self, meas: Measurement) -> np.ndarray:
        return np.array(fingerprint(meas.preview))


def probe(name, params, design):
    """testing.factory of the probe (imported by the solver process)."""
    return PreviewProbe()


def oracle_factory(name, params, design):
    """testing.factory building mpc-oracle whatever the name (the worker must still refuse)."""
    return make_controller("mpc-oracle", params)


def profiles() -> list[RoadPreview | None]:
    """A run of previews as the wire hands them out: one profile re-dated state by state (the
    same heights array), a new one, an invalid one, none (stale), a short one, full-mantissa
    dates and heights."""
    h1 = RNG.normal(0.0, 0.03, (2, 11))
    h2 = RNG.normal(0.0, 0.03, (2, 11))
    out: list[RoadPreview | None] = [None]
    out += [RoadPreview(t=1.7e9 + 0.1 + k * np.pi * 1e-7, ds=1.0, heights=h1) for k in range(3)]
    out += [RoadPreview(t=1.7e9 + 0.3 + 1e-13, ds=0.35, heights=h2) for _ in range(2)]
    out += [RoadPreview(t=1.7e9 + 0.5, ds=1.0, heights=np.zeros((2, 11)), valid=False), None]
    out += [RoadPreview(t=-2.5, ds=0.05, heights=RNG.normal(0.0, 0.1, (2, 3)))]
    out += [RoadPreview(t=1.7e9 + 0.7, ds=1.0, heights=h1)]  # back to the first heights
    return out


def states(previews) -> list[Measurement]:
    return [Measurement(t=1.7e9 + 0.005 * k, x=RNG.normal(0.0, 0.01, 22), speed=19.4, seq=k,
                        preview=pv) for k, pv in enumerate(previews)]


def test_the_request_record_carries_the_preview_bit_for_bit():
    enc, dec = RequestEncoder(), RequestDecoder()
    assert PREVIEW_POINTS == MAX_POINTS  # the most the wire's RoadPreview frames carry
    last_heights = None
    for k, m in enumerate(states(profiles())):
        n = enc.encode(k, 1000 + k, m, 0.004)
        got = dec.preview(bytes(enc.buf[:n]))
        assert fingerprint(got) == fingerprint(m.preview)
        if m.preview is None:
            assert n == REQUEST_BYTES and got is None
            continue
        assert n > REQUEST_BYTES and got.heights.shape == m.preview.heights.shape
        assert np.array_equal(got.heights, m.preview.heights) and not got.heights.flags.writeable
        if last_heights is not None and np.array_equal(last_heights, got.heights):
            assert got.heights is last_heights  # unchanged heights: not rebuilt
        last_heights = got.heights
    too_long = Measurement(t=0.0, x=np.zeros(22), preview=RoadPreview(
        t=0.0, ds=0.25, heights=np.ones((2, PREVIEW_POINTS + 1))))
    assert enc.encode(0, 0, too_long, 0.0) == REQUEST_BYTES and enc.too_long == 1


def run_worker(worker, meas: list[Measurement]) -> list[tuple[float, ...]]:
    """Each state through ``worker`` in turn, waiting for its answer (a liveness bound only)."""
    worker.start(wait=60)
    try:
        out = []
        for k, m in enumerate(meas):
            rid = worker.request(k, m, 1.0, time.monotonic())
            ans = worker.wait(rid, time.monotonic() + 30.0)
            assert ans is not None and ans.status == 0, (k, ans)
            out.append(tuple(ans.forces.tolist()))
        return out
    finally:
        worker.stop()


@pytest.mark.parametrize("kind", ["process", "thread", "inline"])
def test_every_executor_hands_the_controller_the_preview_bit_for_bit(kind):
    spec = WorkerSpec(controller="probe", factory="tests.controller.test_daemon_worker_preview:"
                      "probe", warmup_cycles=2)
    worker = {"process": SolverWorker, "thread": ThreadWorker, "inline": InlineWorker}[kind](spec)
    meas = states(profiles())
    assert run_worker(worker, meas) == [fingerprint(m.preview) for m in meas]


def sensor_run(n: int = 60) -> list[Measurement]:
    """Moving states with a 10 m, 1 m profile every 40 states (re-dated state by state)."""
    out, pv = [], None
    for k in range(n):
        t = 0.005 * k
        if k % 40 == 15:
            h = 0.02 * np.sin(np.arange(11)[None, :] * 0.7 + np.array([[0.0], [0.4]]))
            base = RoadPreview(t=t - 0.05, ds=1.0, heights=h)
        if k >= 15:
            pv = RoadPreview(t=base.t, ds=base.ds, heights=base.heights)
        x = np.zeros(22)
        x[11:15] = 0.05 * np.sin(2 * np.pi * 1.5 * t + np.arange(4))
        out.append(Measurement(t=t, x=x, speed=19.4, seq=k % 256, preview=pv))
    return out


def test_mpc_preview_in_the_solver_process_answers_as_it_does_offline():
    """The registry's mpc-preview in the solver process answers every state exactly as the
    same controller called directly with the same Measurements (preview included); without
    the preview its answers differ (the preview is what the worker carried)."""
    meas = sensor_run()
    worker = SolverWorker(WorkerSpec(controller="mpc-preview", warmup_cycles=5))
    remote = run_worker(worker, meas)
    local = make_controller("mpc-preview", P, P)
    local.reset()
    local.time_budget_s = 1.0
    want = [tuple(np.asarray(local.command(m), dtype=float).tolist()) for m in meas]
    assert local.preview.profiles == 2  # the two profiles, each written once
    # the same answers to a micro-newton, not bit for bit: two processes' BLAS sums may round
    # differently (thread count, array alignment); the preview itself crosses bit for bit
    # (test above), and without it the answers differ by newtons
    np.testing.assert_allclose(remote, want, rtol=1e-9, atol=1e-6)
    blind = make_controller("mpc-preview", P, P)
    blind.reset()
    blind.time_budget_s = 1.0
    without = [tuple(np.asarray(blind.command(Measurement(t=m.t, x=m.x, speed=m.speed,
                                                          seq=m.seq)), dtype=float).tolist())
               for m in meas]
    np.testing.assert_allclose(without[:15], want[:15], rtol=1e-9, atol=1e-6)
    assert np.abs(np.array(without[15:]) - np.array(want[15:])).max() > 1.0


def test_the_daemon_accepts_the_preview_controllers_and_refuses_the_oracle(capsys):
    for name in ("mpc-preview", "mpc-preview-wheelbase"):
        assert config_from_dict({"controller": {"name": name}}, "cfg.yaml").controller.name == name
    with pytest.raises(ConfigError, match=r"cfg\.yaml: controller\.name: 'mpc-oracle' reads the "
                                          r"true road ahead .*no sensor on a truck"):
        config_from_dict({"controller": {"name": "mpc-oracle"}}, "cfg.yaml")
    # by name, nothing built: only the two offline references are refused
    refused = {n for n in CONTROLLERS if registered_offline_only(n)}
    assert refused == {"active-lq", "mpc-oracle"}
    # the command line: a config error (exit 2) naming the controller and why, before any bus
    assert daemon_main(["--controller", "mpc-oracle", "--interface", "virtual",
                        "--channel", "never-opened"]) == 2
    err = capsys.readouterr().err
    assert "controller.name: 'mpc-oracle' reads the true road ahead" in err


def test_the_worker_refuses_an_oracle_from_a_factory():
    spec = WorkerSpec(controller="mpc-preview",
                      factory="tests.controller.test_daemon_worker_preview:oracle_factory")
    with pytest.raises(ValueError, match="'mpc-preview' reads the true road ahead"):
        build_controller(spec)
    assert build_controller(WorkerSpec(controller="mpc-preview")).name == "mpc-preview"
