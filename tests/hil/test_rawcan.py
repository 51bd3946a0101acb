"""The lean bus pieces: raw AF_CAN bus (dbc/rawcan.py) and the recorder (hil/candump.py).

Host: the kernel filter bytes and the candump -L lines are checked against independent
encodings (the kernel's struct layout written out by hand; python-can's own candump reader).
vcan0 (inside the runner): filters, kernel timestamps, sendmmsg and the recorder on a real bus.
"""

from __future__ import annotations

import signal
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from dbc.bus import open_bus
from dbc.rawcan import CAN_EFF_FLAG, CAN_RTR_FLAG, RawCanBus, can_filter_bytes
from hil import candump


def test_kernel_timestamp_reads_so_timestampns_from_ancillary_data():
    import socket

    from dbc.rawcan import SO_TIMESTAMPNS, kernel_timestamp

    ts = struct.pack("@ll", 1765584000, 123456789)  # struct timespec
    other = (socket.SOL_SOCKET, SO_TIMESTAMPNS + 1, b"\x00" * 16)
    assert kernel_timestamp([other, (socket.SOL_SOCKET, SO_TIMESTAMPNS, ts)]) == (
        1765584000, 123456789)
    assert kernel_timestamp([other]) == (0, 0)
    assert kernel_timestamp([(socket.SOL_SOCKET, SO_TIMESTAMPNS, ts[:8])]) == (0, 0)


def test_kernel_drops_reads_so_rxq_ovfl_and_the_recorder_summary_round_trips():
    import socket

    from dbc.rawcan import SO_RXQ_OVFL, SO_TIMESTAMPNS, kernel_drops

    ts = (socket.SOL_SOCKET, SO_TIMESTAMPNS, struct.pack("@ll", 1, 2))
    assert kernel_drops([ts]) is None  # the kernel sends none while nothing was dropped
    assert kernel_drops([ts, (socket.SOL_SOCKET, SO_RXQ_OVFL, struct.pack("=I", 37))]) == 37
    rec = candump.Recording()
    rec.frames, rec.dropped = 1234, 5
    assert candump.parse_summary("noise\n" + rec.summary() + "\n") == (1234, 5)
    assert candump.parse_summary("hil.candump: vcan0: [Errno 19] No such device") is None


def test_filter_bytes_are_struct_can_filter_with_exact_masks():
    b = can_filter_bytes([(0x08FF202F, True), (0x123, False)])
    assert len(b) == 16
    id0, m0, id1, m1 = struct.unpack("=IIII", b)
    assert id0 == 0x08FF202F | 0x80000000 and m0 == 0x1FFFFFFF | 0x80000000 | 0x40000000
    assert id1 == 0x123 and m1 == 0x7FF | 0x80000000 | 0x40000000
    with pytest.raises(ValueError, match="0x800"):
        can_filter_bytes([(0x800, False)])


def test_candump_lines_read_back_by_python_can(tmp_path):
    lines = [candump.format_line(0x0CFF1047 | CAN_EFF_FLAG, 8, bytes(range(8)), 1797100000,
                                 42, "vcan0"),
             candump.format_line(0x123, 3, b"\xab\xcd\xef\x00\x00\x00\x00\x00", 1797100001,
                                 999999, "vcan0"),
             candump.format_line(0x7FF | CAN_RTR_FLAG, 0, bytes(8), 1797100002, 0, "vcan0")]
    assert lines[0] == b"(1797100000.000042) vcan0 0CFF1047#0001020304050607\n"
    p = tmp_path / "x.log"
    p.write_bytes(b"".join(lines))
    msgs = list(can.CanutilsLogReader(str(p)))
    assert [m.arbitration_id for m in msgs] == [0x0CFF1047, 0x123, 0x7FF]
    assert [m.is_extended_id for m in msgs] == [True, False, False]
    assert bytes(msgs[0].data) == bytes(range(8)) and bytes(msgs[1].data) == b"\xab\xcd\xef"
    assert msgs[2].is_remote_frame
    assert msgs[0].timestamp == pytest.approx(1797100000.000042, abs=1e-7)
    assert msgs[1].timestamp == pytest.approx(1797100001.999999, abs=1e-7)


# -- on a real vcan0 --------------------------------------------------------------------------
def _msg(i: int) -> can.Message:
    return can.Message(arbitration_id=0x0CFF1047 + (i << 8), is_extended_id=True,
                       data=bytes([i] * 8))


def test_raw_bus_filters_in_the_kernel_and_stamps_frames(vcan0):
    rx = RawCanBus(vcan0, receive_ids=[(0x08FF202F, True)])
    tx = RawCanBus(vcan0, receive_ids=[])
    try:
        assert rx.recv(0.0) is None
        t0 = time.time()
        tx.send_many([_msg(i) for i in range(5)])  # states: filtered out
        tx.send(can.Message(arbitration_id=0x08FF202F, is_extended_id=True, data=b"\x01\x02"))
        got = rx.recv(1.0)
        assert got is not None and got.arbitration_id == 0x08FF202F and got.is_extended_id
        assert bytes(got.data) == b"\x01\x02" and got.dlc == 2
        assert t0 - 0.1 < got.timestamp < time.time() + 0.1  # kernel receive time, wall clock
        assert rx.recv(0.05) is None  # nothing else passed the filter
    finally:
        rx.shutdown()
        tx.shutdown()


def test_send_many_puts_every_frame_on_the_bus_in_order(vcan0):
    rx = RawCanBus(vcan0)
    tx = RawCanBus(vcan0, receive_ids=[])
    try:
        tx.send_many([_msg(i) for i in range(5)])
        got = [rx.recv(1.0) for _ in range(5)]
        assert [m.arbitration_id for m in got] == [_msg(i).arbitration_id for i in range(5)]
        assert [bytes(m.data) for m in got] == [bytes([i] * 8) for i in range(5)]
    finally:
        rx.shutdown()
        tx.shutdown()


def test_lean_recorder_logs_every_frame_readable_by_the_audit(vcan0, tmp_path):
    log = tmp_path / "rec.log"
    p = subprocess.Popen([sys.executable, "-m", "hil.candump", vcan0, str(log)],
                         stderr=subprocess.PIPE)
    t_end = time.monotonic() + 60
    while not log.exists():
        assert p.poll() is None and time.monotonic() < t_end
        time.sleep(0.05)
    tx = RawCanBus(vcan0, receive_ids=[])
    try:
        for _k in range(200):  # 1000 frames, unpaced bursts of 5
            tx.send_many([_msg(i) for i in range(5)])
    finally:
        tx.shutdown()
    # the recorder wakes every 20 ms and flushes per batch: wait (bounded) until all 1000
    # lines are in (inside a loaded UML 0.1 s was once not enough for the last frame)
    t_end = time.monotonic() + 10
    while time.monotonic() < t_end and log.read_text().count("\n") < 1000:
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    assert p.wait(30) == 0
    assert candump.parse_summary(p.stderr.read().decode()) == (1000, 0)
    msgs = list(can.CanutilsLogReader(str(log)))
    assert len(msgs) == 1000
    assert [m.arbitration_id for m in msgs[:5]] == [_msg(i).arbitration_id for i in range(5)]
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts) and ts[-1] - ts[0] < 30


def test_recorder_socket_counts_the_frames_the_kernel_dropped(vcan0, tmp_path):
    """A receive queue too small for a burst: the kernel drops frames and says how many
    (SO_RXQ_OVFL, stamped on the next frame it queues); the recorder's counts then add up to
    every frame sent."""
    import socket

    sock = candump.open_socket(vcan0, rcvbuf=4096)  # the kernel doubles it: about 10 frames
    tx = RawCanBus(vcan0, receive_ids=[])
    rec = candump.Recording()

    def drain(out):
        while True:
            try:
                candump._one(sock, out, vcan0, rec, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return

    try:
        with open(tmp_path / "small.log", "wb") as out:
            for _k in range(100):  # 500 frames, not read meanwhile
                tx.send_many([_msg(i) for i in range(5)])
            drain(out)
            tx.send(_msg(0))  # carries the drop count of the burst
            drain(out)
    finally:
        tx.shutdown()
        sock.close()
    assert rec.dropped > 0 and rec.frames > 1
    assert rec.frames + rec.dropped == 501
    assert (tmp_path / "small.log").read_text().count("\n") == rec.frames


def _drain(bus, timeout=0.2):
    out = []
    while (m := bus.recv(timeout)) is not None:
        out.append(m)
    return out


def test_open_bus_gives_the_raw_bus_and_python_can_on_request_and_they_interoperate(vcan0):
    raw = open_bus("socketcan", vcan0)
    pc = open_bus("socketcan", vcan0, backend="python-can")
    try:
        assert isinstance(raw, RawCanBus) and isinstance(raw, can.BusABC)
        assert type(pc).__name__ == "SocketcanBus"
        raw.send(_msg(1))
        got = pc.recv(1.0)
        assert got is not None and got.arbitration_id == _msg(1).arbitration_id
        pc.send(_msg(2))
        back = raw.recv(1.0)
        assert back is not None and bytes(back.data) == bytes([2] * 8)
        # both report the kernel receive time on the wall clock
        assert abs(back.timestamp - time.time()) < 1.0 and abs(got.timestamp - time.time()) < 1.0
        assert raw.recv(0.0) is None and pc.recv(0.05) is None  # own frames not echoed
    finally:
        raw.shutdown()
        pc.shutdown()


def test_daemon_receive_filters_admit_states_and_a_foreign_command_only(vcan0):
    """bus.filter_pgns: the five TruckState PGNs and the DamperCommand PGN from any source
    address (the daemon's foreign-sender watchdog needs the latter), nothing else."""
    from controller.daemon.wire import DbcWire
    from dbc.codec import DamperCommand
    from dbc.traffic import simulated_state

    wire = DbcWire()
    rx = open_bus("socketcan", vcan0, can_filters=wire.receive_filters())
    tx = open_bus("socketcan", vcan0, receive_ids=[])
    try:
        states = wire.codec.encode_state(simulated_state(3))
        cmd = wire.codec.encode_command(DamperCommand(seq=3, forces=np.zeros(4)))
        foreign = can.Message(arbitration_id=(cmd.arbitration_id & ~0xFF) | 0x33,
                              is_extended_id=True, data=bytes(cmd.data))
        unknown = can.Message(arbitration_id=0x18FEF100, is_extended_id=True, data=bytes(8))
        std = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01")
        for m in [*states, unknown, std, cmd, foreign]:
            tx.send(m)
        got = [m.arbitration_id for m in _drain(rx)]
        assert got == [m.arbitration_id for m in states] + [cmd.arbitration_id,
                                                            foreign.arbitration_id]
        rx.set_filters(None)  # back to everything
        tx.send(unknown)
        assert [m.arbitration_id for m in _drain(rx)] == [unknown.arbitration_id]
    finally:
        rx.shutdown()
        tx.shutdown()


def test_recv_timeouts_and_receive_own_messages(vcan0):
    bus = RawCanBus(vcan0, receive_own_messages=True)
    try:
        t0 = time.monotonic()
        assert bus.recv(0.0) is None
        assert bus.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045  # waited (loosely: UML stalls only add)
        bus.send(_msg(4))
        own = bus.recv(1.0)
        assert own is not None and own.arbitration_id == _msg(4).arbitration_id
        assert not own.is_rx  # our own frame, as python-can marks it
    finally:
        bus.shutdown()
    with pytest.raises(can.CanError, match="vcan-nonexistent"):
        RawCanBus("vcan-nonexistent")


def test_fd_frames_when_the_link_carries_them(vcan0):
    rx = RawCanBus(vcan0, fd=True)
    tx = RawCanBus(vcan0, receive_ids=[], fd=True)
    try:
        msg = can.Message(arbitration_id=0x0CFF1047, is_extended_id=True, is_fd=True,
                          bitrate_switch=True, data=bytes(range(64)))
        try:
            tx.send(msg)
        except can.CanOperationError as exc:
            pytest.skip(f"{vcan0} does not carry CAN FD frames (mtu 16): {exc}")
        got = rx.recv(1.0)
        assert got is not None and got.is_fd and got.bitrate_switch
        assert bytes(got.data) == bytes(range(64))
        tx.send(_msg(5))  # classic frames on an FD socket stay classic
        got = rx.recv(1.0)
        assert got is not None and not got.is_fd and bytes(got.data) == bytes([5] * 8)
    finally:
        rx.shutdown()
        tx.shutdown()


def test_a_stop_signal_never_cuts_a_frame_of_the_recording(tmp_path, monkeypatch):
    """SIGTERM arriving while the recorder takes a frame (here: inside that frame's recvmsg)
    ends the recording after the queue is drained: every queued frame is a line, each line is
    counted (the summary's frames equal the log's lines)."""
    from dbc.rawcan import FRAME

    class FakeSocket:
        def __init__(self, n: int, kill_at: int) -> None:
            self.left, self.kill_at, self.taken = n, kill_at, 0

        def recvmsg(self, *_):
            if not self.left:
                raise BlockingIOError
            self.left -= 1
            self.taken += 1
            if self.taken == self.kill_at:  # the handler runs before recvmsg returns
                signal.raise_signal(signal.SIGTERM)
            return FRAME.pack(0x123, 2, b"\x01\x02" + bytes(6)), [], 0, None

        def close(self) -> None:
            pass

    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        for kill_at in (1, 3, 5):
            fake = FakeSocket(5, kill_at)
            monkeypatch.setattr(candump, "open_socket", lambda channel, s=fake: s)
            log = tmp_path / f"k{kill_at}.log"
            rec = candump.record("vcan0", str(log), batch=0.0)
            assert rec.frames == log.read_bytes().count(b"\n") == 5, kill_at
    finally:
        signal.signal(signal.SIGTERM, before[0])
        signal.signal(signal.SIGINT, before[1])
