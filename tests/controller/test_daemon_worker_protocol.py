"""controller/daemon/worker/protocol.py: the three executors satisfy the Worker protocol, and
the protocol names everything the daemon and the rig use of an executor."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import pytest

from controller.daemon.config import load_config, resolved_executor
from controller.daemon.main import worker_spec
from controller.daemon.worker import EXECUTORS, Worker, WorkerSpec, make_worker

ROOT = Path(__file__).resolve().parents[2]
# the modules that hold an executor: the loop and its parts, the daemon's entry point, the rig
# and its bench
USERS = ("controller/daemon/loop.py", "controller/daemon/loop_base.py",
         "controller/daemon/supervision.py", "controller/daemon/runloop.py",
         "controller/daemon/main.py", "hil/rig.py", "hil/benchmarks/loop.py")


def protocol_members() -> tuple[set[str], set[str], set[str]]:
    """(data attributes, properties, methods) the Worker protocol declares."""
    data = set(Worker.__annotations__)
    props = {k for k, v in vars(Worker).items() if isinstance(v, property)}
    methods = {k for k, v in vars(Worker).items()
               if inspect.isfunction(v) and not k.startswith("_")}
    return data, props, methods


def accepts(impl: inspect.Signature, proto: inspect.Signature) -> list[str]:
    """Why a method with signature ``impl`` cannot stand where ``proto`` is declared ([]: it
    can): each parameter of the protocol is accepted by name, with a default where the
    protocol has one, and every extra parameter has a default."""
    why = []
    for name, p in proto.parameters.items():
        q = impl.parameters.get(name)
        if q is None:
            why.append(f"no parameter {name!r}")
        elif p.default is not p.empty and q.default is q.empty:
            why.append(f"{name!r} has no default")
    why += [f"extra parameter {n!r} without a default" for n, q in impl.parameters.items()
            if n not in proto.parameters and q.default is q.empty
            and q.kind not in (q.VAR_POSITIONAL, q.VAR_KEYWORD)]
    return why


@pytest.mark.parametrize("kind", sorted(EXECUTORS))
def test_each_executor_satisfies_the_protocol(kind):
    cls = EXECUTORS[kind]
    w = cls(WorkerSpec(controller="passive"))  # constructed only: nothing is started
    assert isinstance(w, Worker) and w.kind == kind
    data, props, methods = protocol_members()
    assert methods >= {"start", "poll_ready", "stop", "kill", "restart", "reap", "discard",
                       "oldest_age", "request", "wait", "drain"}
    for name in props:
        assert isinstance(inspect.getattr_static(cls, name), property), name
    for name in methods:
        impl = inspect.signature(getattr(cls, name))
        assert not accepts(impl, inspect.signature(getattr(Worker, name))), (name, impl)
    for name in data:
        assert hasattr(w, name), name
    assert (w.ready, w.outstanding, w.restarts, w.dead, w.reap()) == (False, 0, 0, False, 0)


def test_something_missing_a_member_is_not_a_worker():
    class NoDrain:
        kind, ready, outstanding, late_discarded, skipped, discarded, restarts = ("x", False,
                                                                                  0, 0, 0, 0, 0)
        controller_info: dict = {}
        pid, dead = None, False

        def start(self, wait=60.0): ...
        def poll_ready(self, timeout=0.0): ...
        def stop(self, timeout=2.0): ...
        def kill(self): ...
        def restart(self): ...
        def reap(self): ...
        def discard(self, rid): ...
        def oldest_age(self, now): ...
        def request(self, seq64, meas, budget, now): ...
        def wait(self, rid, deadline, clock=None, spin=0.0): ...

    assert not isinstance(NoDrain(), Worker)
    NoDrain.drain = lambda self, clock=None: 0  # type: ignore[attr-defined]
    assert isinstance(NoDrain(), Worker)
    # a signature the loop cannot call: the check above would name it
    assert accepts(inspect.signature(lambda self, rid: None),
                   inspect.signature(Worker.wait)) == ["no parameter 'deadline'",
                                                       "no parameter 'clock'",
                                                       "no parameter 'spin'"]


def _is_worker(e: ast.expr, names: set[str]) -> bool:
    return ((isinstance(e, ast.Name) and e.id in names)
            or (isinstance(e, ast.Attribute) and e.attr == "worker"))


def used_members(path: Path) -> set[str]:
    """The attributes a module reads, writes or calls on its executor: ``<x>.worker.A``,
    ``worker.A``, ``w.A`` where ``w`` is a ``<x>.worker`` or a parameter typed as one, and
    ``getattr(<executor>, "A", ...)``."""
    out: set[str] = set()
    for fn in ast.walk(ast.parse(path.read_text())):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        names = {"worker"}
        names |= {t.id for n in ast.walk(fn) if isinstance(n, ast.Assign)
                  and isinstance(n.value, ast.Attribute) and n.value.attr == "worker"
                  for t in n.targets if isinstance(t, ast.Name)}
        names |= {a.arg for a in fn.args.args if a.annotation is not None
                  and "Worker" in ast.unparse(a.annotation)}

        for n in ast.walk(fn):
            if isinstance(n, ast.Attribute) and _is_worker(n.value, names):
                out.add(n.attr)
            if (isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                    and n.func.id == "getattr" and len(n.args) >= 2
                    and _is_worker(n.args[0], names) and isinstance(n.args[1], ast.Constant)):
                out.add(n.args[1].value)
    return out


def test_the_protocol_names_what_the_daemon_and_the_rig_use():
    data, props, methods = protocol_members()
    used = set().union(*(used_members(ROOT / p) for p in USERS))
    public = {a for a in used if not a.startswith("_")}
    assert {"ready", "outstanding", "wait", "request", "restart", "stop"} <= public  # seen
    assert public <= data | props | methods, public - (data | props | methods)


@pytest.mark.parametrize("executor,controller", [("process", "passive"), ("thread", "passive"),
                                                 ("inline", "passive"), ("auto", "mpc"),
                                                 ("auto", "passive")])
def test_make_worker_builds_the_configured_executor(executor, controller):
    cfg = load_config(None, {"controller": {"name": controller, "executor": executor}})
    w = make_worker(cfg, worker_spec(cfg))
    assert type(w) is EXECUTORS[resolved_executor(cfg)] and w.kind == resolved_executor(cfg)
