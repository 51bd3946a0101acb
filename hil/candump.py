"""A lean bus recorder: every frame of a SocketCAN channel to a candump ``-L`` log.

    python -m hil.candump vcan0 bus.log      (SIGTERM / SIGINT: drain, flush, exit 0)

Why not ``candump -L``: inside User-Mode Linux every syscall costs ~21 us and candump spends
three per frame (``select``, ``recvmsg``, and a ``write`` of one line because it flushes stdout
after every frame; writes to the hostfs root are dearer still). At 7 frames per 5 ms cycle that
was ~14 % of UML's one CPU (measured 2026-12-12, docs/soak.md). This recorder
wakes every 20 ms and takes everything queued, one non-blocking ``recvmsg`` per frame (kernel
receive timestamp, ``SO_TIMESTAMPNS``), formats the line in Python and writes through a 1 MiB
buffer. The socket is set up by :func:`dbc.rawcan.open_raw_socket` (as the daemon's and the
plant's bus: 8 MB receive buffer, kernel timestamps; importing it loads python-can, ~0.25 s
once at start in UML). The log is byte-compatible with ``candump -L`` (``(sec.usec) IFACE
ID#DATA``; 3 hex digits for standard ids, 8 for extended, ``R`` for remote frames), so
``truck-hil audit`` and python-can read it the same way.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import time
from dataclasses import dataclass
from typing import BinaryIO

from dbc.rawcan import (
    CAN_EFF_FLAG,
    CAN_EFF_MASK,
    CAN_ERR_FLAG,
    CAN_RTR_FLAG,
    CMSG_SPACE_DROPS,
    FRAME,
    RCVBUF_BYTES,
    SO_RCVBUFFORCE,
    kernel_drops,
    kernel_timestamp,
    open_raw_socket,
)


def format_line(can_id: int, dlc: int, data: bytes, sec: int, usec: int, iface: str) -> bytes:
    """One candump -L line for a raw ``struct can_frame`` (id with its flag bits)."""
    if can_id & CAN_ERR_FLAG:
        ident = f"{can_id & (CAN_EFF_MASK | CAN_ERR_FLAG):08X}"
    elif can_id & CAN_EFF_FLAG:
        ident = f"{can_id & CAN_EFF_MASK:08X}"
    else:
        ident = f"{can_id & 0x7FF:03X}"
    body = "R" if can_id & CAN_RTR_FLAG else data[:dlc].hex().upper()
    return f"({sec:010d}.{usec:06d}) {iface} {ident}#{body}\n".encode()


def open_socket(channel: str, rcvbuf: int = RCVBUF_BYTES) -> socket.socket:
    """Every frame of ``channel``, kernel receive timestamps and drop counter
    (dbc.rawcan.open_raw_socket)."""
    return open_raw_socket(channel, None, rcvbuf, drops=True)


@dataclass
class Recording:
    """Counts of one recording: frames written, frames the kernel dropped before the recorder
    read them (its receive queue was full: the log is incomplete)."""

    frames: int = 0
    dropped: int = 0

    def summary(self) -> str:
        """The recorder's last stderr line, parsed by ``parse_summary``."""
        return f"hil.candump: {self.frames} frames, {self.dropped} dropped"


def parse_summary(text: str) -> tuple[int, int] | None:
    """(frames, dropped) from the recorder's stderr (its last summary line), else None."""
    for line in reversed(text.splitlines()):
        parts = line.split()
        if len(parts) == 5 and parts[0] == "hil.candump:" and parts[2] == "frames,":
            try:
                return int(parts[1]), int(parts[3])
            except ValueError:
                return None
    return None


def _one(sock: socket.socket, out: BinaryIO, iface: str, rec: Recording,
         flags: int = 0) -> None:
    data, anc, _f, _a = sock.recvmsg(FRAME.size, CMSG_SPACE_DROPS, flags)
    sec, nsec = kernel_timestamp(anc)
    if len(anc) > 1:  # the drop counter rides along only once it is non-zero
        dropped = kernel_drops(anc)
        if dropped is not None:
            rec.dropped = dropped
    can_id, dlc, payload = FRAME.unpack_from(data)
    out.write(format_line(can_id, dlc, payload, sec, nsec // 1000, iface))
    rec.frames += 1


def _drain(sock: socket.socket, out: BinaryIO, iface: str, rec: Recording) -> None:
    """Write every frame queued on ``sock`` (without waiting)."""
    while True:
        try:
            _one(sock, out, iface, rec, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return


def record(channel: str, path: str, ready_fd: int | None = None, batch: float = 0.02
           ) -> Recording:
    """Record until SIGTERM/SIGINT; returns the counts (frames written, dropped by the kernel
    for a full receive queue). ``batch``: s between reads (each takes everything queued)."""
    sock = open_socket(channel)
    rec = Recording()
    stopped: list[int] = []

    def stop(*_: object) -> None:
        # only a flag: an exception raised here could land between a frame's line and its
        # count (a line the summary does not count) or before its line (a frame lost)
        stopped.append(1)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    with open(path, "wb", buffering=1 << 20) as out:
        if ready_fd is not None:
            os.write(ready_fd, b"1")
        while not stopped:
            # Batches: sleep, then take everything queued. Each frame keeps its kernel
            # receive timestamp, so reading late changes nothing in the log, and the
            # recorder is woken ~1/batch s instead of once per frame (a context switch
            # per wake-up is dear inside UML). The 8 MB receive buffer holds ~2 s of
            # traffic at the rig's 1400 frames/s.
            time.sleep(batch)
            _drain(sock, out, channel, rec)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        _drain(sock, out, channel, rec)  # what is already queued
    sock.close()
    return rec


class BusRecorder:
    """Records every frame of a python-can channel from its own bus object, in a thread: into a
    python-can Logger (``path``: any format by suffix) or, without a path, into ``messages``.
    The rig's recorder where :func:`record` does not apply (the in-process ``virtual`` bus, a
    non-candump log format); the soak and the demo use this one class."""

    def __init__(self, interface: str, channel: str, path: str | os.PathLike | None = None,
                 rt_priority: int = 0) -> None:
        """``rt_priority``: SCHED_FIFO of the recording thread where permitted (0: normal). In
        a process whose other threads are real-time and share its GIL, a recorder at normal
        priority that ordinary load preempts while it holds the GIL stalls them all."""
        import threading

        import can

        from dbc.bus import open_bus

        self.bus = open_bus(interface, channel)
        sock = getattr(self.bus, "socket", None)
        if sock is not None:  # socketcan: room for bursts
            for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, opt, 8 << 20)
                    break
                except OSError:
                    continue
        self.logger = can.Logger(str(path)) if path is not None else None
        self.messages: list = []
        self.channel = channel if interface != "virtual" else "vcan0"
        self.n = 0
        self._stop = threading.Event()
        self.rt_priority = rt_priority
        self.thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        if self.rt_priority:
            from hil.sched import try_sched_fifo

            try_sched_fifo(self.rt_priority)  # this thread only (Linux: pid 0 = the caller)
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is not None:
                self._put(msg)

    def _put(self, msg) -> None:
        if self.logger is not None:
            msg.channel = self.channel
            self.logger.on_message_received(msg)
        else:
            self.messages.append(msg)
        self.n += 1

    def stop(self) -> int:
        """Stop, take what is still queued, close; returns the number of frames recorded."""
        self._stop.set()
        self.thread.join(5.0)
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                break
            self._put(msg)
        if self.logger is not None:
            self.logger.stop()
        self.bus.shutdown()
        return self.n


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: python -m hil.candump CHANNEL LOGFILE", file=sys.stderr)
        return 2
    try:
        rec = record(argv[0], argv[1])
    except OSError as exc:
        print(f"hil.candump: {argv[0]}: {exc}", file=sys.stderr)
        return 3
    print(rec.summary(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
