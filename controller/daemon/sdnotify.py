"""A tiny systemd notify client (``sd_notify(3)`` protocol) for the controller daemon.

systemd (``Type=notify``) passes ``$NOTIFY_SOCKET``: a path of an AF_UNIX datagram socket, or an
abstract socket written with a leading ``@``. The service sends newline-separated ``KEY=VALUE``
assignments: ``READY=1`` once start-up is complete, ``WATCHDOG=1`` at least every half of
``$WATCHDOG_USEC`` microseconds (from the control loop itself, so a hung loop is restarted),
``STATUS=...`` free text for ``systemctl status``, ``STOPPING=1`` on a clean shutdown.

Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a cheap no-op returning False, so the
daemon calls it unconditionally. Send errors never raise into the control loop: they are counted
in :attr:`Notifier.errors` and the call returns False.

The stand-in for systemd's socket that tests and HIL runs listen on is
:class:`hil.sdnotify.NotifyListener`.
"""

from __future__ import annotations

import os
import socket
import threading
from collections.abc import Mapping
from dataclasses import dataclass


def socket_address(value: str) -> str | bytes:
    """The ``sendto`` address for a ``$NOTIFY_SOCKET`` value.

    Returns:
        The path (str) of an absolute ``/path``; ``\\0name`` (bytes) of an abstract ``@name``.

    Raises:
        ValueError: empty, or neither an absolute path nor ``@name`` (e.g. a vsock address).
    """
    if not value:
        raise ValueError("NOTIFY_SOCKET is empty")
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if not value.startswith("/"):
        raise ValueError(
            f"NOTIFY_SOCKET={value!r}: expected an absolute path or @abstract-name "
            "(vsock addresses are not supported)"
        )
    return value


def watchdog_interval(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog timeout from ``$WATCHDOG_USEC``, or None when disabled.

    As ``sd_watchdog_enabled(3)``: disabled when unset, or when ``$WATCHDOG_PID`` is set and names
    another process. The service must ping at least every half of it (``interval / 2``).

    Args:
        env: the environment; None: os.environ.
        pid: this process's id; None: os.getpid().

    Returns:
        s; None when disabled.

    Raises:
        ValueError: naming the variable, for a malformed or non-positive value.
    """
    env = os.environ if env is None else env
    raw = env.get("WATCHDOG_USEC")
    if raw is None or raw == "":
        return None
    try:
        usec = int(raw)
    except ValueError:
        raise ValueError(f"WATCHDOG_USEC={raw!r} is not an integer (microseconds)") from None
    if usec <= 0:
        raise ValueError(f"WATCHDOG_USEC={raw!r} must be positive")
    wpid = env.get("WATCHDOG_PID")
    if wpid:
        try:
            target = int(wpid)
        except ValueError:
            raise ValueError(f"WATCHDOG_PID={wpid!r} is not a process id") from None
        if target != (os.getpid() if pid is None else pid):
            return None
    return usec / 1e6


@dataclass
class Notifier:
    """Sender of sd_notify messages to ``address`` (None: read ``$NOTIFY_SOCKET``)."""

    address: str | None = None

    def __post_init__(self) -> None:
        value = self.address if self.address is not None else os.environ.get("NOTIFY_SOCKET")
        self._target: str | bytes | None = socket_address(value) if value else None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.sent = 0
        self.errors = 0
        self.last_error: OSError | None = None

    @property
    def enabled(self) -> bool:
        """True when there is a notify socket to talk to."""
        return self._target is not None

    def notify(self, *assignments: str, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` lines (``notify("READY=1")`` or ``notify(STATUS="ok")``).

        Args:
            assignments: ``KEY=VALUE`` strings.
            fields: KEY=value, the same as the string ``KEY=value``.

        Returns:
            True if the datagram was sent, False when disabled or on a send error.

        Raises:
            ValueError: an assignment is not ``KEY=VALUE``.
        """
        if self._target is None:
            return False
        lines = list(assignments) + [f"{k}={v}" for k, v in fields.items()]
        for line in lines:
            if "=" not in line or "\n" in line.split("=", 1)[0]:
                raise ValueError(f"sd_notify assignment must be KEY=VALUE, got {line!r}")
        payload = "\n".join(lines).encode()
        with self._lock:
            try:
                if self._sock is None:
                    kind = socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                    self._sock = socket.socket(socket.AF_UNIX, kind)
                self._sock.sendto(payload, self._target)
            except OSError as exc:
                self.errors += 1
                self.last_error = exc
                return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` and ``MAINPID`` (and ``STATUS=status`` if given): start-up finished.

        Sent once the bus is open and the loop running.
        """
        extra = {"STATUS": status} if status is not None else {}
        return self.notify("READY=1", f"MAINPID={os.getpid()}", **extra)

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the control loop is alive (call at least every WatchdogSec/2)."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """``STATUS=text`` shown by ``systemctl status`` (one line)."""
        return self.notify(f"STATUS={text.splitlines()[0] if text else ''}")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1`` (and ``STATUS=status`` if given): clean shutdown started."""
        extra = {"STATUS": status} if status is not None else {}
        return self.notify("STOPPING=1", **extra)

    def close(self) -> None:
        """Close the datagram socket (reopened on the next send)."""
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


class WatchdogPinger:
    """Rate limiter for watchdog pings from a fast loop: ``tick(now)`` sends at most every
    ``period`` seconds (default: half of ``$WATCHDOG_USEC``), so the 200 Hz loop can call it
    every cycle at the cost of one comparison. Disabled (no-op) without a watchdog."""

    def __init__(
        self, notifier: Notifier, period: float | None = None, env: Mapping[str, str] | None = None
    ) -> None:
        if period is None:
            timeout = watchdog_interval(env)
            period = timeout / 2 if timeout is not None else None
        if period is not None and period <= 0:
            raise ValueError(f"watchdog ping period must be positive, got {period} s")
        self.notifier = notifier
        self.period = period
        self._next = float("-inf")

    @property
    def enabled(self) -> bool:
        """True when there is a ping period and a notify socket."""
        return self.period is not None and self.notifier.enabled

    def tick(self, now: float) -> bool:
        """Ping if due at monotonic time ``now`` (s); True if a ping was sent."""
        if self.period is None or now < self._next:
            return False
        self._next = now + self.period
        return self.notifier.watchdog()
