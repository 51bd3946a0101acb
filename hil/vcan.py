"""A real SocketCAN ``vcan0`` anywhere: run a command natively or inside User-Mode Linux.

Two ways to give a command a kernel CAN stack:

* **native**: the host kernel has SocketCAN (``socket(AF_CAN)`` works). Missing vcan interfaces
  are created with ``ip link add dev NAME type vcan`` (needs root) and the command runs as a
  normal child process.
* **uml**: the host kernel has no CAN (``socket(AF_CAN)`` fails with EAFNOSUPPORT, as on CI
  machines with ``CONFIG_CAN`` unset). A User-Mode Linux kernel (Debian ``user-mode-linux``) is
  booted with the host's root filesystem as its root (hostfs), loads can, can-raw, can-bcm,
  can-dev and vcan from ``/usr/lib/uml/modules/<version>``, brings up ``lo`` and the requested
  vcans, mounts /proc, /sys and /dev/shm, and runs the command with the caller's working
  directory and exported environment. The command's stdout and stderr are written to files on
  the host filesystem (hostfs writes go straight through to the host) and streamed back to the
  caller's stdout and stderr while it runs; its exit status is returned. Boot costs about 1.7-2.5
  s (``truck-hil bench vcan_run``), so callers should boot once per session, not per test. On
  hosts with AVX-512/AMX, UML 6.1 needs the ptrace shim of :mod:`hil.uml_shim` (built with cc).
  The guest side is :mod:`hil.uml_guest`.

Exit status: the command's own, or :data:`EXIT_RUNNER_ERROR` (125, as ``docker run`` does) when
the runner itself could not run it (UML missing, crashed, setup failed, timeout), always with a
message on stderr saying what happened. Inside the runner the environment variable
:data:`RUNNER_ENV` is set to ``native`` or ``uml`` so that test fixtures can fail instead of
skipping when a vcan is missing there.
"""

from __future__ import annotations

import errno
import os
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, BinaryIO

from hil import uml_guest, uml_host

# The UML side's names (hil/uml_guest.py), part of this module's interface too.
from hil.uml_guest import OPTIONAL_MODULES as OPTIONAL_MODULES
from hil.uml_guest import REQUIRED_MODULES as REQUIRED_MODULES
from hil.uml_guest import SOFTIRQ_PRIORITY as SOFTIRQ_PRIORITY
from hil.uml_guest import UML_BINARY_DEFAULT as UML_BINARY_DEFAULT
from hil.uml_guest import UML_BINARY_ENV as UML_BINARY_ENV
from hil.uml_guest import UML_MODULES_ROOT as UML_MODULES_ROOT
from hil.uml_guest import UML_PACKAGES as UML_PACKAGES
from hil.uml_guest import RunnerError as RunnerError
from hil.uml_guest import uml_binary as uml_binary
from hil.uml_guest import uml_kernel_version as uml_kernel_version
from hil.uml_guest import uml_missing, which_in_sbin

EXIT_RUNNER_ERROR = 125
RUNNER_ENV = "TRUCK_HIL_VCAN_RUNNER"
VCANS_ENV = "TRUCK_HIL_VCANS"
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_IFF_UP = 0x1


# --------------------------------------------------------------------------- diagnosis


def socketcan_error() -> OSError | None:
    """The error of ``socket(AF_CAN, SOCK_RAW, CAN_RAW)``, or None if the kernel has SocketCAN."""
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return exc
    s.close()
    return None


def _errno_text(exc: OSError) -> str:
    name = errno.errorcode.get(exc.errno or 0, str(exc.errno))
    return f"errno {exc.errno} {name} ({exc.strerror})"


def interface_exists(name: str) -> bool:
    """True if a network interface ``name`` exists (any type)."""
    return Path("/sys/class/net", name).exists()


def interface_is_up(name: str) -> bool:
    """True if interface ``name`` has IFF_UP set."""
    try:
        flags = int(Path("/sys/class/net", name, "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & _IFF_UP)










def vcan_unavailable_reason(channel: str = "vcan0") -> str | None:
    """Why a SocketCAN bus on ``channel`` cannot be opened here, or None if it can.

    The message says exactly what is missing and how to get it.
    """
    exc = socketcan_error()
    if exc is not None:
        msg = (
            f"SocketCAN is not available: socket(AF_CAN) failed with {_errno_text(exc)}; "
            "the kernel has no CAN support (CONFIG_CAN). Run the vcan tests through "
            "`truck-hil vcan-run -- .venv/bin/python -m pytest -m vcan`, which boots "
            "User-Mode Linux"
        )
        missing = uml_missing()
        return f"{msg}; but {missing}" if missing else msg
    if not interface_exists(channel):
        return (
            f"CAN interface {channel!r} does not exist (bind would fail with ENODEV); create it "
            f"as root with `ip link add dev {channel} type vcan && ip link set up dev {channel}` "
            "or run through `truck-hil vcan-run --vcans "
            f"{channel} -- COMMAND`"
        )
    if not interface_is_up(channel):
        return f"CAN interface {channel!r} is down; run `ip link set up dev {channel}` as root"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        try:
            s.bind((channel,))
        finally:
            s.close()
    except OSError as bind_exc:
        return f"cannot bind a CAN_RAW socket to {channel!r}: {_errno_text(bind_exc)}"
    return None


def strict_environment(env: Mapping[str, str] | None = None) -> bool:
    """True where a missing vcan must be a failure, not a skip: CI or inside the runner."""
    env = os.environ if env is None else env
    ci = env.get("CI", "").strip().lower() in ("1", "true", "yes", "on")
    return ci or bool(env.get(RUNNER_ENV))


def set_receive_buffer(sock: socket.socket, nbytes: int) -> int:
    """Raise a socket's receive buffer to ``nbytes`` (SO_RCVBUFFORCE if root, else SO_RCVBUF).

    UML drains only a few thousand frames/s per python-can receiver; an 8-32 MiB buffer keeps
    every frame of a burst. Returns the effective size the kernel reports (Linux doubles the
    requested value for bookkeeping).
    """
    if nbytes <= 0:
        raise ValueError(f"receive buffer size must be positive, got {nbytes}")
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, nbytes)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, nbytes)
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


# --------------------------------------------------------------------------- running


@dataclass
class RunResult:
    """Outcome of :func:`run`: exit status, mode used and wall times in seconds."""

    returncode: int
    mode: str
    wall_s: float
    boot_s: float | None = None
    message: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    host: uml_host.HostPlacement | None = None  # UML: the guest's host CPU and priority


def choose_mode(mode: str = "auto") -> str:
    """Resolve ``auto`` to ``native`` (host has SocketCAN) or ``uml``."""
    if mode not in ("auto", "native", "uml"):
        raise ValueError(f"mode must be auto, native or uml, got {mode!r}")
    if mode != "auto":
        return mode
    return "native" if socketcan_error() is None else "uml"


def run(
    command: Sequence[str],
    vcans: Sequence[str] = ("vcan0",),
    *,
    timeout: float | None = None,
    mode: str = "auto",
    mem: str = "2G",
    cwd: str | os.PathLike[str] | None = None,
    env: Mapping[str, str] | None = None,
    stdout: BinaryIO | None = None,
    stderr: BinaryIO | None = None,
    rt_throttle: bool = False,
    softirq_priority: int = SOFTIRQ_PRIORITY,
    host_cpu: int | str | None = "auto",
    host_priority: int = uml_host.HOST_RT_PRIORITY,
) -> RunResult:
    """Run ``command`` with the SocketCAN interfaces ``vcans`` present and up.

    ``stdout``/``stderr`` are binary streams receiving the command's output (default: this
    process's). ``rt_throttle``: keep the UML guest's real-time throttling (default off inside
    UML, see ``_init_script``; a native host's setting is never touched); ``softirq_priority``:
    SCHED_FIFO priority of the UML guest's ksoftirqd (0: left at SCHED_OTHER); ``host_cpu``,
    ``host_priority``: the guest's host CPU and host SCHED_FIFO priority (:mod:`hil.uml_host`;
    UML only). Never raises for runner failures: they give ``returncode`` 125 and a message
    (also written to ``stderr``).
    """
    out = stdout if stdout is not None else sys.stdout.buffer
    err = stderr if stderr is not None else sys.stderr.buffer
    if not command:
        return _fail(err, "auto", "no command given", 0.0)
    for name in vcans:
        if not name or not name.replace("_", "").replace("-", "").isalnum() or len(name) > 15:
            return _fail(err, mode, f"invalid interface name {name!r} (1-15 of [A-Za-z0-9_-])", 0)
    try:
        chosen = choose_mode(mode)
    except ValueError as exc:
        return _fail(err, mode, str(exc), 0.0)
    cwd = os.fspath(cwd) if cwd is not None else os.getcwd()
    env = dict(os.environ if env is None else env)
    if chosen == "native":
        return _run_native(command, vcans, timeout, cwd, env, out, err)
    try:
        placement = uml_host.plan(host_cpu, host_priority)
    except ValueError as exc:
        return _fail(err, "uml", str(exc), 0.0)
    return _run_uml(command, vcans, timeout, mem, cwd, env, out, err, rt_throttle,
                    softirq_priority, placement)


def _run_uml(command: Sequence[str], vcans: Sequence[str], timeout: float | None, mem: str,
             cwd: str, env: dict[str, str], out: BinaryIO, err: BinaryIO, rt_throttle: bool,
             softirq_priority: int, placement: uml_host.HostPlacement) -> RunResult:
    """The command inside a UML guest (hil/uml_guest.py), with RUNNER_ENV ``uml``."""
    env = {**env, RUNNER_ENV: "uml", VCANS_ENV: ",".join(vcans)}
    g = uml_guest.run_guest(command, vcans, timeout, mem, cwd, env, out, err, rt_throttle,
                            softirq_priority, placement)
    if g.returncode is None:
        return _fail(err, "uml", g.failure, g.wall_s)
    return RunResult(g.returncode, "uml", g.wall_s, boot_s=g.boot_s, host=placement)


def _fail(err: BinaryIO, mode: str, message: str, wall: float) -> RunResult:
    line = f"truck-hil vcan-run: {message}\n"
    try:
        err.write(line.encode())
        err.flush()
    except (OSError, ValueError):
        pass
    return RunResult(EXIT_RUNNER_ERROR, mode, wall, message=message)


def _run_native(
    command: Sequence[str],
    vcans: Sequence[str],
    timeout: float | None,
    cwd: str,
    env: dict[str, str],
    out: BinaryIO,
    err: BinaryIO,
) -> RunResult:
    t0 = time.monotonic()
    for name in vcans:
        problem = _ensure_native_vcan(name)
        if problem:
            return _fail(err, "native", problem, time.monotonic() - t0)
    env[RUNNER_ENV] = "native"
    env[VCANS_ENV] = ",".join(vcans)
    use_own = out is _std_buffer("stdout") and err is _std_buffer("stderr")
    try:
        proc = subprocess.Popen(
            list(command),
            cwd=cwd,
            env=env,
            stdout=None if use_own else subprocess.PIPE,
            stderr=None if use_own else subprocess.PIPE,
        )
    except OSError as exc:
        return _fail(err, "native", f"cannot start {command[0]!r}: {exc}", time.monotonic() - t0)
    pumps = [] if use_own else [_Pump(proc.stdout, out), _Pump(proc.stderr, err)]
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        for p in pumps:
            p.join()
        return _fail(err, "native", f"command timed out after {timeout} s and was killed",
                     time.monotonic() - t0)
    for p in pumps:
        p.join()
    return RunResult(rc, "native", time.monotonic() - t0)


def _std_buffer(name: str) -> BinaryIO | None:
    stream = getattr(sys, name, None)
    return getattr(stream, "buffer", None)


def _ensure_native_vcan(name: str) -> str | None:
    """Create/bring up vcan ``name`` on a SocketCAN host; a message if that is impossible."""
    steps: list[list[str]] = []
    if not interface_exists(name):
        if not Path("/sys/module/vcan").exists():
            steps.append(["modprobe", "vcan"])
        steps.append(["ip", "link", "add", "dev", name, "type", "vcan"])
    if not interface_exists(name) or not interface_is_up(name):
        steps.append(["ip", "link", "set", "up", "dev", name])
    tools = "iproute2 kmod"
    for step in steps:
        exe = which_in_sbin(step[0])
        if exe is None:
            return f"{name} is missing and {step[0]!r} is not installed (apt-get install {tools})"
        res = subprocess.run([exe, *step[1:]], capture_output=True, text=True, check=False)
        if res.returncode != 0 and step[0] != "modprobe":
            hint = " (needs root: use sudo, or create it once yourself)" if os.geteuid() else ""
            return (
                f"`{shlex.join(step)}` failed{hint}: {res.stderr.strip() or res.returncode}"
            )
    return None


class _Pump(threading.Thread):
    """Copy a pipe to a binary stream until EOF."""

    def __init__(self, src: IO[bytes] | None, dst: BinaryIO) -> None:
        super().__init__(daemon=True)
        self.src, self.dst = src, dst
        self.start()

    def run(self) -> None:
        src = self.src
        if src is None:
            return
        while chunk := os.read(src.fileno(), 65536):
            self.dst.write(chunk)
            self.dst.flush()






































