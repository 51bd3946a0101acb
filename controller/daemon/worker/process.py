"""The solver in its own process, so a solve stuck in C code holding the GIL cannot delay the
daemon's timing path: :class:`SolverWorker`, the main process's handle of it.

The main process sends each state as one fixed-size binary record over a pipe (pipe.py) and
waits for the answer only until the cycle's deadline (:meth:`SolverWorker.wait`); late answers
are recognised by their request id and discarded. The solver process (child.py) solves the
newest request it has and answers every one.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from typing import Any

from plant.state import Measurement

from .child import _worker_main
from .ledger import RequestLedger
from .pipe import (
    K_FAIL,
    K_READY,
    STOP_RECORD,
    Answer,
    RequestEncoder,
    answer_fields,
    fail_text,
    readable,
    ready_info,
)
from .protocol import Clock, WorkerError
from .spec import FORKSERVER_PRELOAD, NO_STALL, WorkerSpec


def _spin_until(fd: int, now: float, spin_end: float, clock: Clock) -> float:
    """Poll ``fd`` without sleeping until data waits or ``spin_end``; the clock's last read."""
    while now < spin_end and not readable(fd, 0.0):
        now = clock()
    return now


class SolverWorker(RequestLedger):
    """Main-process handle of the solver process."""

    kind = "process"

    def __init__(self, spec: WorkerSpec, start_method: str | None = None) -> None:
        super().__init__()
        self.spec = spec
        method = start_method or spec.start_method
        self._ctx: Any = mp.get_context(method)
        if method == "forkserver":
            # (the forkserver is one per daemon process: it starts with the first solver and
            # imports these then; a factory's own module is imported by the solver itself)
            self._ctx.set_forkserver_preload(list(FORKSERVER_PRELOAD))
        self._proc: Any = None
        self._conn: Any = None
        self.ready = False
        self.restarts = 0
        self.failed = ""
        self.controller_info: dict = {}  # the controller's design timing (controller_timing)
        self._dying: list = []  # killed processes not reaped yet (kill(wait=0))
        self._encoder = RequestEncoder()  # (self-contained records: a restart needs no reset)

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, wait: float | None = 60.0) -> None:
        """Start the solver process; unless ``wait`` is None, block until it is ready.

        Args:
            wait: s to wait for READY; None: return at once (then :meth:`poll_ready`).

        Raises:
            WorkerError: not ready within ``wait`` s (the process is killed), or the build failed.
        """
        parent, child = self._ctx.Pipe(duplex=True)
        self._proc = self._ctx.Process(target=_worker_main, args=(child, self.spec),
                                       name="truck-hil-solver", daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent
        self.ready = False
        self._forget()
        if wait is not None:
            deadline = time.monotonic() + wait
            while not self.ready:
                if not self.poll_ready(max(0.0, deadline - time.monotonic())):
                    if time.monotonic() >= deadline:
                        self.kill()
                        raise WorkerError(f"solver worker not ready within {wait:g} s")

    def poll_ready(self, timeout: float = 0.0) -> bool:
        """Whether the READY record has come, waiting for it up to ``timeout`` s (0: no wait).

        Raises:
            WorkerError: the process exited or died during start-up, or its build failed (FAIL;
                the process is killed).
        """
        if self.ready:
            return True
        assert self._conn is not None
        try:
            if not self._conn.poll(timeout):
                if self._proc is not None and not self._proc.is_alive():
                    raise WorkerError(f"solver worker exited (code {self._proc.exitcode})")
                return False
            data = self._conn.recv_bytes()
        except (EOFError, OSError) as exc:
            raise WorkerError(f"solver worker died during start-up ({exc})") from exc
        if data[0] == K_FAIL:
            self.kill()
            raise WorkerError(f"solver worker failed to build controller "
                              f"{self.spec.controller!r}: {fail_text(data)}")
        self.ready = data[0] == K_READY
        if self.ready and len(data) > 1:
            self.controller_info = ready_info(data)
        return self.ready

    def stop(self, timeout: float = 2.0) -> None:
        """Send STOP and join the process up to ``timeout`` s (then kill it); reap killed ones."""
        if self._proc is None:
            return
        try:
            if self._conn is not None:
                self._conn.send_bytes(STOP_RECORD)
        except (OSError, ValueError):
            pass
        self._proc.join(timeout)
        if self._proc.is_alive():
            self.kill()
        self._proc = None
        for p in self._dying:  # killed by a restart: they exit now, reaped here
            p.join(timeout)
        self.reap()

    def kill(self, wait: float = 1.0) -> None:
        """SIGKILL our own child (a solver stuck in C cannot be stopped any other way).

        Args:
            wait: s to wait for it to be reaped; 0: do not wait (it is reaped later, by
                :meth:`reap`: joining here could hold the control loop for up to ``wait``, and
                a killed process can be slow to exit inside UML).
        """
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            if wait > 0:
                self._proc.join(wait)
            else:
                self._dying.append(self._proc)
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def reap(self) -> int:
        """Reap killed solver processes that have exited, without blocking.

        Returns:
            How many are still exiting.
        """
        if self._dying:  # (nothing allocated in the usual case: called after every cycle)
            self._dying = [p for p in self._dying if p.is_alive()]
        return len(self._dying)

    def restart(self) -> None:
        """Kill a hung solver process and start a fresh one, waiting for neither.

        The old one is reaped later, the new one is polled with :meth:`poll_ready`: called from
        the control loop, which keeps sending fallbacks meanwhile. Counted in ``restarts``.
        """
        self.kill(wait=0.0)
        self.reap()
        self.restarts += 1
        self.start(wait=None)

    @property
    def pid(self) -> int | None:
        """The solver process's id; None before the first start and after :meth:`stop`."""
        return self._proc.pid if self._proc is not None else None

    @property
    def dead(self) -> bool:
        """The solver process was started and has exited."""
        return self._proc is not None and not self._proc.is_alive()

    # -- per cycle -----------------------------------------------------------------------------
    def request(self, seq64: int, meas: Measurement, budget: float, now: float,
                stall: int = NO_STALL) -> int:
        """Send one state to the solver process (arguments and result as ``Worker.request``).

        Raises:
            OSError, ValueError: the solver's pipe is gone.
        """
        assert self._conn is not None
        rid = self._new_id()
        enc = self._encoder
        self._conn.send_bytes(enc.buf, 0, enc.encode(rid, seq64, meas, budget, stall))
        self._sent(rid, now)
        return rid

    def _read(self, clock: Clock) -> Answer | None:
        """One message from the worker: an Answer, or None for READY / FAIL (handled here)
        and for an answer nobody wants (discarded)."""
        assert self._conn is not None
        data = self._conn.recv_bytes()
        raw = answer_fields(data)
        if raw is None:
            if data and data[0] == K_READY:
                self.ready = True
            elif data and data[0] == K_FAIL:
                self.ready = False
                self.failed = fail_text(data)
            return None
        return self._take(raw, clock)

    def wait(self, rid: int, deadline: float, clock: Clock = time.monotonic,
             spin: float = 0.0) -> Answer | None:
        """``Worker.wait``: the answer to ``rid`` by ``deadline``, polled for ``spin`` s first
        (None also when the pipe is gone)."""
        if self._conn is None:
            return None
        fd = self._conn.fileno()
        now = clock()
        spin_end = min(now + spin, deadline)
        while True:
            try:
                now = _spin_until(fd, now, spin_end, clock)
                if not readable(fd, max(deadline - now, 0.0)):
                    return None
                ans = self._read(clock)
            except (EOFError, OSError, ValueError):
                return None
            if ans is None:
                now = clock()
                continue
            if self._is_for(ans, rid):
                return ans
            now = ans.received
            if now >= deadline:
                return None

    def drain(self, clock: Clock = time.monotonic) -> int:
        """Read and drop every answer already waiting (late ones), without blocking.

        Nothing outstanding once ready: nothing can be waiting (every request gets exactly one
        answer), so no syscall (the loop drains twice per cycle).

        Returns:
            How many were dropped.
        """
        n = 0
        if self._conn is None or (self.outstanding <= 0 and self.ready):
            return 0
        try:
            fd = self._conn.fileno()
            while readable(fd, 0.0):
                ans = self._read(clock)
                if ans is not None:
                    self._late(ans.status)
                    n += 1
        except (EOFError, OSError):
            pass
        return n
