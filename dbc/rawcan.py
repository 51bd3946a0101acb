"""A lean SocketCAN bus: one raw AF_CAN socket behind python-can's bus API, few syscalls.

``dbc.bus.open_bus("socketcan", ...)`` returns a :class:`RawCanBus` by default (``backend=
"python-can"`` gives python-can's own ``SocketcanBus``). It is a ``can.BusABC`` with the calls the
project uses (``send``, ``recv``, ``shutdown``, ``fileno``, ``set_filters``, ``channel_info``,
``socket``; ``send_periodic`` and ``can.Notifier`` work through BusABC) and it returns
``can.Message`` objects, so callers need not care which back end they have.

Why: inside User-Mode Linux (the CI's vcan0) every syscall costs about 8-21 us (no vDSO), and a
python-can ``SocketcanBus`` spends several per frame (``time()`` in ``BusABC.recv``, ``select``
and ``recvmsg`` per receive; ``time()`` + ``send`` per transmit): ~47 us per call measured there
against 9-11 us for this socket. Here:

- ``recv(0)``: one non-blocking ``recvmsg`` (``MSG_DONTWAIT``); ``recv(t > 0)``: ``select`` only
  when the last receive found the queue empty (else a non-blocking ``recvmsg`` first: a frame
  already queued costs one syscall, a wait two); ``recv(None)``: one blocking ``recvmsg``.
  ``recv`` is overridden, not BusABC's wrapper (one clock read and a loop per call): the kernel
  applies the filters, so there is nothing left for the wrapper to do.
- **kernel acceptance filters** (``CAN_RAW_FILTER``): python-can's ``can_filters`` (``can_id``,
  ``can_mask``, optional ``extended``, same meaning as in python-can) or ``receive_ids``, exact
  (id, is_extended) pairs for data frames only; the process is woken only for what it admits.
- **kernel receive timestamps** (``SO_TIMESTAMPNS``, CLOCK_REALTIME: the clock python-can and
  candump report) as ``Message.timestamp``.
- ``send``: one ``send`` syscall per frame (a full device queue raises ``CanOperationError`` at
  once, as python-can does); :meth:`RawCanBus.send_many`: several frames in one ``sendmmsg``.
- ``SO_RCVBUFFORCE`` (8 MB by default; ``SO_RCVBUF`` when not permitted), so a burst after a stall
  is not dropped.
- own frames are not received unless ``receive_own_messages`` (as python-can); CAN FD frames
  with ``fd=True`` (``CAN_RAW_FD_FRAMES``).

:func:`open_raw_socket` is the socket set-up on its own (the lean recorder hil/candump.py uses it).
"""

from __future__ import annotations

import errno
import select
import socket
import struct
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import can

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x7FF
CANFD_BRS, CANFD_ESI = 0x01, 0x02
SOL_CAN_RAW = getattr(socket, "SOL_CAN_RAW", 101)
CAN_RAW_FILTER = getattr(socket, "CAN_RAW_FILTER", 1)
CAN_RAW_RECV_OWN_MSGS = getattr(socket, "CAN_RAW_RECV_OWN_MSGS", 4)
CAN_RAW_FD_FRAMES = getattr(socket, "CAN_RAW_FD_FRAMES", 5)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)  # ancillary uint32: frames the kernel dropped
RCVBUF_BYTES = 8 << 20
FRAME = struct.Struct("=IB3x8s")  # struct can_frame: can_id, len, pad/res0/len8_dlc, data
FD_FRAME = struct.Struct("=IBBxx64s")  # struct canfd_frame: can_id, len, flags, res0/1, data
_TIMESPEC = struct.Struct("@ll")
CMSG_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def kernel_timestamp(ancillary: Iterable[tuple[int, int, bytes]]) -> tuple[int, int]:
    """(s, ns) of the ``SO_TIMESTAMPNS`` kernel receive timestamp in ``recvmsg``'s ancillary
    data (CLOCK_REALTIME), or (0, 0) if it carries none."""
    for level, typ, val in ancillary:
        if level == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS and len(val) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(val)
            return sec, nsec
    return 0, 0


_U32 = struct.Struct("=I")
CMSG_SPACE_DROPS = CMSG_SPACE + socket.CMSG_SPACE(_U32.size)  # timestamp + drop counter


def kernel_drops(ancillary: Iterable[tuple[int, int, bytes]]) -> int | None:
    """The socket's count of frames dropped for a full receive queue (``SO_RXQ_OVFL``,
    cumulative since the socket opened), or None when the ancillary data carries none (the
    kernel attaches it only once the count is non-zero)."""
    for level, typ, val in ancillary:
        if level == socket.SOL_SOCKET and typ == SO_RXQ_OVFL and len(val) >= _U32.size:
            return int(_U32.unpack_from(val)[0])
    return None


def can_filter_bytes(ids: Iterable[tuple[int, bool]]) -> bytes:
    """``struct can_filter[]`` admitting exactly the given (id, is_extended) frames (data
    frames only: RTR and error frames are not admitted)."""
    out = b""
    for fid, ext in ids:
        if ext:
            if not 0 <= fid <= CAN_EFF_MASK:
                raise ValueError(f"extended CAN id 0x{fid:X} out of range")
            mask = CAN_EFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG
            out += struct.pack("=II", fid | CAN_EFF_FLAG, mask)
        else:
            if not 0 <= fid <= CAN_SFF_MASK:
                raise ValueError(f"standard CAN id 0x{fid:X} out of range")
            out += struct.pack("=II", fid, CAN_SFF_MASK | CAN_EFF_FLAG | CAN_RTR_FLAG)
    return out


def python_can_filter_bytes(filters: Sequence[Mapping[str, Any]]) -> bytes:
    """``struct can_filter[]`` for python-can's ``can_filters`` (``<id> & can_mask == can_id &
    can_mask``; with ``extended`` only frames of that id kind), as python-can's socketcan back
    end sets them. Raises ValueError naming a malformed entry."""
    out = b""
    for i, f in enumerate(filters):
        try:
            can_id, can_mask = int(f["can_id"]), int(f["can_mask"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"can_filters[{i}] = {f!r}: needs integer 'can_id' and 'can_mask'"
                             ) from exc
        if not (0 <= can_id <= 0xFFFFFFFF and 0 <= can_mask <= 0xFFFFFFFF):
            raise ValueError(f"can_filters[{i}] = {f!r}: id/mask out of 32-bit range")
        if "extended" in f:
            can_mask |= CAN_EFF_FLAG
            if f["extended"]:
                can_id |= CAN_EFF_FLAG
        out += struct.pack("=II", can_id & 0xFFFFFFFF, can_mask & 0xFFFFFFFF)
    return out


def open_raw_socket(channel: str, filters: bytes | None = None, rcvbuf: int = RCVBUF_BYTES,
                    timestamps: bool = True, receive_own_messages: bool = False,
                    fd: bool = False, drops: bool = False) -> socket.socket:
    """A raw CAN socket bound to ``channel``: kernel ``filters`` (``struct can_filter[]`` bytes;
    None admits everything, b"" nothing), ``SO_TIMESTAMPNS``, a receive buffer of ``rcvbuf``
    bytes (forced when permitted), with ``drops`` the ``SO_RXQ_OVFL`` drop counter in the
    ancillary data (``kernel_drops``; room: ``CMSG_SPACE_DROPS``). Raises OSError (AF_CAN
    missing: EAFNOSUPPORT; no such interface: ENODEV)."""
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        if filters is not None:
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, filters)
        if receive_own_messages:
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_RECV_OWN_MSGS, 1)
        if fd:
            sock.setsockopt(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
        if timestamps:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        if drops:
            sock.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        for opt in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
                break
            except OSError:
                continue
        sock.bind((channel,))
    except BaseException:
        sock.close()
        raise
    return sock


def pack_frame(msg: can.Message) -> bytes:
    """The kernel's ``struct can_frame`` (or ``canfd_frame`` for an FD message) of ``msg``."""
    fid = int(msg.arbitration_id)
    if msg.is_extended_id:
        fid |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        fid |= CAN_RTR_FLAG
    if msg.is_error_frame:
        fid |= CAN_ERR_FLAG
    data = bytes(msg.data)
    if msg.is_fd:
        flags = (CANFD_BRS if msg.bitrate_switch else 0) | (CANFD_ESI if msg.error_state_indicator
                                                            else 0)
        return FD_FRAME.pack(fid, len(data), flags, data)
    if len(data) > 8:
        raise ValueError(f"classic CAN frame 0x{msg.arbitration_id:X} with {len(data)} data "
                         "bytes (max 8; set is_fd for CAN FD)")
    return FRAME.pack(fid, msg.dlc if msg.is_remote_frame else len(data), data)


class _MultiSend:
    """Preallocated ``struct mmsghdr[capacity]`` for libc ``sendmmsg`` through ctypes."""

    def __init__(self, libc: Any, capacity: int, frame_size: int) -> None:
        import ctypes

        class Iovec(ctypes.Structure):
            _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

        class Msghdr(ctypes.Structure):
            _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
                        ("iov", ctypes.POINTER(Iovec)), ("iovlen", ctypes.c_size_t),
                        ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                        ("flags", ctypes.c_int)]

        class Mmsghdr(ctypes.Structure):
            _fields_ = [("hdr", Msghdr), ("len", ctypes.c_uint)]

        self.capacity = capacity
        self.frame_size = frame_size
        self._ct = ctypes
        self._buf = ctypes.create_string_buffer(frame_size * capacity)
        self._iov = (Iovec * capacity)()
        self._msgs = (Mmsghdr * capacity)()
        base = ctypes.addressof(self._buf)
        for i in range(capacity):
            self._iov[i].base = base + i * frame_size
            self._iov[i].len = frame_size
            self._msgs[i].hdr.iov = ctypes.pointer(self._iov[i])
            self._msgs[i].hdr.iovlen = 1
        self._fn = libc.sendmmsg
        self._fn.restype = ctypes.c_int
        self._fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]

    @classmethod
    def create(cls, capacity: int, frame_size: int = FRAME.size) -> _MultiSend | None:
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            if not hasattr(libc, "sendmmsg"):
                return None
            return cls(libc, capacity, frame_size)
        except (OSError, AttributeError):
            return None

    def send(self, fd: int, frames: list[bytes]) -> int:
        """Frames (packed can_frame bytes, all of ``frame_size``) sent; raises on an error."""
        ct = self._ct
        data = b"".join(frames)
        ct.memmove(self._buf, data, len(data))
        n = self._fn(fd, ct.addressof(self._msgs), len(frames), 0)
        if n < 0:
            e = ct.get_errno()
            raise can.CanOperationError(f"sendmmsg: {errno.errorcode.get(e, e)}", e)
        return n


class RawCanBus(can.BusABC):
    """A raw AF_CAN socket as a python-can bus (module docstring).

    ``can_filters``: python-can filters, applied in the kernel; ``receive_ids``: (id,
    is_extended) pairs to admit exactly (kernel filter; an empty list admits nothing: a
    send-only socket). Neither: every frame. ``bitrate`` is ignored (as python-can's socketcan:
    the link's bitrate is set with ``ip link``)."""

    def __init__(self, channel: str, can_filters: Sequence[Mapping[str, Any]] | None = None,
                 receive_ids: Iterable[tuple[int, bool]] | None = None,
                 receive_own_messages: bool = False, fd: bool = False,
                 rcvbuf: int = RCVBUF_BYTES, bitrate: int | None = None, **kwargs: Any) -> None:
        if kwargs:
            raise ValueError(f"RawCanBus: unknown option(s) {sorted(kwargs)} (known: "
                             "can_filters, receive_ids, receive_own_messages, fd, rcvbuf, "
                             "bitrate); python-can's SocketcanBus takes more: backend="
                             "'python-can'")
        if can_filters and receive_ids is not None:
            raise ValueError("RawCanBus: give can_filters or receive_ids, not both")
        self.channel = str(channel)
        self.channel_info = f"raw AF_CAN socket on {channel}"
        self._fd_mode = bool(fd)
        if fd:
            self._can_protocol = can.CanProtocol.CAN_FD
        ids = None if receive_ids is None else list(receive_ids)
        kfilter = can_filter_bytes(ids) if ids is not None else None
        try:
            sock = open_raw_socket(self.channel, kfilter, rcvbuf, True, receive_own_messages, fd)
        except (OSError, AttributeError) as exc:
            if isinstance(exc, AttributeError) or getattr(exc, "errno", None) in (
                    errno.EAFNOSUPPORT, errno.EPROTONOSUPPORT):
                raise can.CanInterfaceNotImplementedError(
                    f"raw AF_CAN socket not available on this kernel: {exc}") from exc
            raise can.CanInitializationError(
                f"cannot bind a raw CAN socket to {channel!r}: {exc}",
                getattr(exc, "errno", None)) from exc
        self.socket = sock
        self._fd = sock.fileno()
        self._size = FD_FRAME.size if fd else FRAME.size
        self._empty = True  # the last receive found the queue empty
        self._mmsg = _MultiSend.create(8)
        self._recvmsg = sock.recvmsg
        self._opened = False
        super().__init__(channel=self.channel, can_filters=can_filters)  # type: ignore[arg-type]
        self._opened = True

    # -- filters ----------------------------------------------------------------------------
    def _apply_filters(self, filters: Sequence[Mapping[str, Any]] | None) -> None:
        """python-can filters into the kernel (None: admit everything; while opening, None
        keeps the socket's ``receive_ids`` filter)."""
        if not filters and not self._opened:
            return
        data = python_can_filter_bytes(filters) if filters else struct.pack("=II", 0, 0)
        self.socket.setsockopt(SOL_CAN_RAW, CAN_RAW_FILTER, data)

    def _matches_filters(self, msg: can.Message) -> bool:
        return True  # the kernel applied them

    # -- receive ----------------------------------------------------------------------------
    def _recv_once(self, flags: int) -> can.Message | None:
        try:
            data, anc, mflags, _addr = self._recvmsg(self._size, CMSG_SPACE, flags)
        except (BlockingIOError, InterruptedError):
            self._empty = True
            return None
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                self._empty = True
                return None
            raise can.CanOperationError(f"recvmsg on {self.channel}: {exc}", exc.errno) from exc
        self._empty = False
        sec, nsec = kernel_timestamp(anc)
        ts = sec + 1e-9 * nsec
        if len(data) == FD_FRAME.size:
            can_id, n, fflags, payload = FD_FRAME.unpack(data)
            ext = bool(can_id & CAN_EFF_FLAG)
            return can.Message(timestamp=ts, arbitration_id=can_id & (CAN_EFF_MASK if ext
                                                                       else CAN_SFF_MASK),
                               is_extended_id=ext, is_error_frame=bool(can_id & CAN_ERR_FLAG),
                               is_fd=True, bitrate_switch=bool(fflags & CANFD_BRS),
                               error_state_indicator=bool(fflags & CANFD_ESI), dlc=n,
                               data=payload[:n], channel=self.channel,
                               is_rx=not mflags & socket.MSG_CONFIRM, check=False)
        can_id, dlc, payload = FRAME.unpack_from(data)
        ext = bool(can_id & CAN_EFF_FLAG)
        rtr = bool(can_id & CAN_RTR_FLAG)
        return can.Message(timestamp=ts, arbitration_id=can_id & (CAN_EFF_MASK if ext
                                                                   else CAN_SFF_MASK),
                           is_extended_id=ext, is_remote_frame=rtr,
                           is_error_frame=bool(can_id & CAN_ERR_FLAG), dlc=dlc,
                           data=b"" if rtr else payload[:dlc], channel=self.channel,
                           is_rx=not mflags & socket.MSG_CONFIRM, check=False)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next admitted frame, or None after ``timeout`` s (0: only what is queued, one
        syscall; None: block)."""
        if timeout is None:
            return self._recv_once(0)
        if not self._empty or timeout <= 0.0:
            msg = self._recv_once(socket.MSG_DONTWAIT)
            if msg is not None or timeout <= 0.0:
                return msg
        try:
            ready, _, _ = select.select([self._fd], [], [], timeout)
        except InterruptedError:
            return None
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"select on {self.channel}: {exc}") from exc
        if not ready:
            return None
        return self._recv_once(socket.MSG_DONTWAIT)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def fileno(self) -> int:
        return self._fd

    # -- send -------------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """One ``send`` syscall (``timeout`` is accepted for python-can compatibility: a vcan
        or a CAN device queue that is full fails at once with CanOperationError)."""
        if msg.is_fd and not self._fd_mode:
            raise can.CanOperationError(f"CAN FD frame on {self.channel} opened without fd=True")
        try:
            self.socket.send(pack_frame(msg))
        except ValueError as exc:
            raise can.CanOperationError(f"send on {self.channel}: {exc}") from exc
        except OSError as exc:
            raise can.CanOperationError(f"send on {self.channel}: {exc}", exc.errno) from exc

    def send_many(self, msgs: Sequence[can.Message]) -> None:
        """All (classic) frames in one ``sendmmsg`` syscall when libc has it (else one ``send``
        each). Beside the syscalls saved, the receivers find the whole burst on their socket
        when they are woken, instead of being woken (a context switch, dear in UML) per frame."""
        if (self._mmsg is None or len(msgs) > self._mmsg.capacity
                or any(m.is_fd for m in msgs)):
            for m in msgs:
                self.send(m)
            return
        try:
            frames = [pack_frame(m) for m in msgs]
        except ValueError as exc:
            raise can.CanOperationError(f"send on {self.channel}: {exc}") from exc
        sent = self._mmsg.send(self._fd, frames)
        if sent < len(frames):
            raise can.CanOperationError(f"sendmmsg on {self.channel}: {sent} of {len(frames)} "
                                        "frames sent")

    def shutdown(self) -> None:
        super().shutdown()
        self.socket.close()
