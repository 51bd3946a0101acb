"""The machine's floor for ``truck-hil bench loop``: the same state source and bus, answered by a
bare echo instead of the daemon.

The echo thread reads the five state frames and, on the last one, sends one pre-built 8-byte
command frame at once (case ``floor``); with ``pipe`` it first makes the round trip the daemon
makes to its solver process (one request record of the daemon's size over a
``multiprocessing`` pipe to a child that answers with one answer record at once:
``floor+pipe``). Nothing is decoded, checked or solved. So its latency is what the machine
costs for the wake-ups and syscalls alone (a sleeping thread woken by the bus, and two process
wake-ups for the pipe), measured in the same run as the daemon's cases: the bench's ratio
``latency_p99_vs_floor`` says how much of the daemon's tail is its own work and how much the
machine's. Latency here and in the daemon cases' ``latency_from_source`` is the same
definition: the source's clock just before it sends the state's first frame -> the command on
the bus (CLOCK_MONOTONIC, shared by all processes).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time

import can
import numpy as np

from controller.daemon.worker import ANSWER_BYTES, REQUEST_BYTES
from hil.sched import try_sched_fifo


def _echo_main(conn, fifo_priority: int | None, cpu: int | None) -> None:  # pragma: no cover
    """Child: answer every request record with one answer record at once, until b"" comes."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    if fifo_priority:
        try_sched_fifo(fifo_priority)
    answer = bytes(ANSWER_BYTES)
    conn.send_bytes(b"ready")
    while True:
        data = conn.recv_bytes()
        if not data:
            return
        conn.send_bytes(answer)


class Echo:
    """The bare answerer, run in a thread of its own on ``bus`` (see the module docstring).
    ``sent[k]`` is the monotonic time the answer to state k was on the bus, ``got[k]`` when its
    last frame was read; ``roundtrip[k]`` the pipe's round trip (NaN without a pipe)."""

    def __init__(self, bus: can.BusABC, n: int, last_id: int, pipe: bool,
                 fifo_priority: int | None, cpu: int | None) -> None:
        self.bus, self.n, self.last_id = bus, n, last_id
        self.fifo_priority, self.cpu = fifo_priority, cpu
        self.sent = np.full(n, np.nan)
        self.got = np.full(n, np.nan)
        self.roundtrip = np.full(n, np.nan)
        self.sched_fifo = False
        self._stop = threading.Event()
        self._conn = self._proc = None
        if pipe:
            ctx = mp.get_context("spawn")
            self._conn, child = ctx.Pipe(duplex=True)
            self._proc = ctx.Process(target=_echo_main, daemon=True,
                                     args=(child, fifo_priority, cpu))
            self._proc.start()
            child.close()
            if not self._conn.poll(60) or self._conn.recv_bytes() != b"ready":
                raise RuntimeError("the floor's echo process did not start")
        self._thread = threading.Thread(target=self._main, daemon=True, name="floor-echo")

    def start(self) -> None:
        self._thread.start()

    def _main(self) -> None:
        if self.cpu is not None:
            os.sched_setaffinity(0, {self.cpu})
        if self.fifo_priority:
            self.sched_fifo = try_sched_fifo(self.fifo_priority)
        cmd = can.Message(arbitration_id=0x18FF0000, is_extended_id=True, data=bytes(8))
        req = bytes(REQUEST_BYTES)
        conn, k = self._conn, 0
        while not self._stop.is_set() and k < self.n:
            msg = self.bus.recv(0.05)
            if msg is None or msg.arbitration_id != self.last_id:
                continue
            self.got[k] = time.monotonic()
            if conn is not None:
                conn.send_bytes(req)
                conn.recv_bytes()
                self.roundtrip[k] = time.monotonic() - self.got[k]
            self.bus.send(cmd)
            self.sent[k] = time.monotonic()
            k += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        if self._conn is not None:
            try:
                self._conn.send_bytes(b"")
            except OSError:
                pass
            assert self._proc is not None
            self._proc.join(5)
            if self._proc.is_alive():
                self._proc.kill()
            self._conn.close()
