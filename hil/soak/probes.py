"""Process probes of the soak (from /proc): memory and CPU per process, the daemon's solver
processes, the solver killer and the memory sampler with its report."""

from __future__ import annotations

import math
import os
import signal
import threading
import time
from typing import Any


# -- processes, recorder, memory ----------------------------------------------------------------
def rss_kb(pid: int) -> int | None:
    """VmRSS of a process in kB (None if gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """utime + stime of a process in s (None if gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields_ = f.read().rsplit(")", 1)[1].split()
        return (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def is_spawned_worker(pid: int) -> bool:
    """Whether the process was started by multiprocessing's spawn (the daemon's solver with
    ``controller.worker_start: spawn``); False for a zombie (no command line) or a gone one."""
    cmd = _cmdline(pid)
    return b"spawn_main" in cmd and b"--multiprocessing-fork" in cmd


def is_forkserver(pid: int) -> bool:
    """Whether the process runs a multiprocessing forkserver's command line
    (``controller.worker_start: forkserver``, the default). A daemon's child that does is its
    forkserver; the forkserver's children (forked, no exec: the same command line) are the
    daemon's solver processes."""
    return b"multiprocessing.forkserver" in _cmdline(pid)


def solver_pids(daemon_pid: int) -> list[int]:
    """The daemon's solver processes: its spawned children, or the children of its
    forkserver (controller.daemon.worker.SolverWorker), oldest first."""
    out = []
    for c in children(daemon_pid):
        if is_spawned_worker(c):
            out.append(c)
        elif is_forkserver(c):
            out.extend(g for g in children(c) if _cmdline(g))
    return out


def solver_pid(daemon_pid: int) -> int | None:
    """The daemon's running solver process, None if none is running (the newest, if a killed
    one is not reaped yet: a zombie has no command line and is not listed)."""
    pids = solver_pids(daemon_pid)
    return pids[-1] if pids else None


class SolverKiller:
    """SIGKILLs the daemon's solver process every ``every`` s from ``start`` on (the soak's
    solver-restart check): ``poll`` is called from the soak's wait loop."""

    def __init__(self, daemon_pid: int, every: float, start: float) -> None:
        self.daemon_pid, self.every = daemon_pid, every
        self.t0 = time.monotonic()
        self.next = self.t0 + start + every
        # t_s (since the plant's start), wall (time.time(), the bus log's clock), pid (None:
        # no solver was running)
        self.kills: list[dict[str, Any]] = []

    def poll(self) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next += self.every
        pid = solver_pid(self.daemon_pid)
        if pid is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pid = None
        self.kills.append({"t_s": round(now - self.t0, 3), "wall": time.time(), "pid": pid})

    def report(self) -> dict[str, Any]:
        done = [k for k in self.kills if k["pid"] is not None]
        return {"every_s": self.every, "kills": len(done),
                "no_solver_running": len(self.kills) - len(done), "at": self.kills}


class MemorySampler:
    """Samples VmRSS of named processes (and their children) every ``interval`` s."""

    def __init__(self, pids: dict[str, int], interval: float) -> None:
        self.pids = dict(pids)
        self.interval = interval
        self.samples: list[dict[str, Any]] = []
        self.cpu: dict[str, float] = {}  # process -> CPU s (utime + stime) at the last sample
        self.cpu0: dict[str, float] = {}  # process -> CPU s at its first sample (window start)
        self.t_cpu0: dict[str, float] = {}  # process -> monotonic s of that first sample
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._labels: dict[int, str] = {}  # child pid -> its series name (stable across restarts)
        self.thread = threading.Thread(target=self._run, name="memory", daemon=True)

    def add(self, name: str, pid: int) -> None:
        self.pids[name] = pid

    def sample(self) -> None:
        row: dict[str, Any] = {"t_s": round(time.monotonic() - self._t0, 3)}
        for name, pid in list(self.pids.items()):
            row[name] = rss_kb(pid)
            self._cpu(name, cpu_s(pid))
            kids: list[tuple[int, str | None]] = [(c, None) for c in children(pid)]
            for c, role in kids:
                if role is None and is_forkserver(c):  # its children are the solvers
                    role = "forkserver"
                    kids.extend((g, "solver") for g in children(c))
                label = self._labels.get(c) or self._label(name, c, role)
                row[label] = rss_kb(c)
                self._cpu(label, cpu_s(c))
        self.samples.append(row)

    def _label(self, parent: str, pid: int, role: str | None = None) -> str:
        """Series name of a new child: ``parent.solver`` for the solver process, then
        ``parent.solver.2``, ``.3`` ... for the ones a restart started; ``parent.forkserver``
        for the forkserver they are forked from; ``parent.childN`` for any other child (e.g.
        multiprocessing's resource tracker). Each is its own series with its own warm-up
        (memory_report), so a fresh solver is not read as growth."""
        taken = [v for v in self._labels.values() if v.startswith(parent + ".")]
        if role == "forkserver":
            label = f"{parent}.forkserver"
        elif role == "solver" or is_spawned_worker(pid):
            k = sum(v.startswith(f"{parent}.solver") for v in taken)
            label = f"{parent}.solver" + (f".{k + 1}" if k else "")
        else:
            label = f"{parent}.child{sum('.child' in v for v in taken)}"
        self._labels[pid] = label
        return label

    def _cpu(self, name: str, cpu: float | None) -> None:
        if cpu is None:
            return
        self.cpu[name] = cpu
        if name not in self.cpu0:
            self.cpu0[name], self.t_cpu0[name] = cpu, time.monotonic()

    def cpu_window(self) -> dict[str, dict[str, float]]:
        """Per process: CPU s used between its first and its last sample, the wall s of that
        window and the fraction of one CPU (what the rig leaves of UML's single CPU)."""
        now = time.monotonic()
        out = {}
        for name, c in self.cpu.items():
            wall = max(now - self.t_cpu0[name], 1e-9)
            used = c - self.cpu0[name]
            out[name] = {"cpu_s": round(used, 3), "wall_s": round(wall, 3),
                         "cpu_fraction": round(used / wall, 4)}
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def start(self) -> MemorySampler:
        self._t0 = time.monotonic()
        self.sample()
        self.thread.start()
        return self

    def stop(self) -> list[dict[str, Any]]:
        self._stop.set()
        if self.thread.ident is not None:
            self.thread.join(2.0)
            self.sample()
        return self.samples


def memory_report(samples: list[dict[str, Any]], warmup: float, limit_mb: float,
                  ready: dict[str, float] | None = None) -> dict[str, Any]:
    """Per process: RSS at the end of its warm-up (``warmup`` s from its first sample: a
    solver process started by a restart mid-run has its own; ``ready``: series -> t_s from
    which it counts instead, e.g. when a restarted solver answered again), max after it,
    growth (MB); over = growth > limit."""
    names = sorted({k for s in samples for k in s if k != "t_s"})
    out: dict[str, Any] = {"limit_mb": limit_mb, "warmup_s": warmup, "processes": {},
                           "samples": samples}
    over = []
    for name in names:
        pts = [(s["t_s"], s[name]) for s in samples if s.get(name) is not None]
        if not pts:
            continue
        t_warm = max(pts[0][0] + warmup, (ready or {}).get(name, -math.inf))
        after = [v for t, v in pts if t >= t_warm] or [pts[-1][1]]
        base = after[0]
        growth = (max(after) - base) / 1024.0
        out["processes"][name] = {"from_s": pts[0][0], "baseline_s": round(t_warm, 3),
                                  "rss_start_mb": pts[0][1] / 1024.0,
                                  "rss_after_warmup_mb": base / 1024.0,
                                  "rss_max_mb": max(v for _, v in pts) / 1024.0,
                                  "rss_end_mb": pts[-1][1] / 1024.0, "growth_mb": growth}
        if growth > limit_mb:
            over.append(f"{name} grew {growth:.1f} MB after the warm-up (limit {limit_mb:g} MB)")
    out["over_limit"] = over
    return out
