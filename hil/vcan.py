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
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, BinaryIO

from controller import realtime
from hil import uml_host, uml_shim

EXIT_RUNNER_ERROR = 125
RUNNER_ENV = "TRUCK_HIL_VCAN_RUNNER"
VCANS_ENV = "TRUCK_HIL_VCANS"
UML_BINARY_ENV = "TRUCK_HIL_UML"
UML_BINARY_DEFAULT = "/usr/bin/linux.uml"
SOFTIRQ_PRIORITY = realtime.SOFTIRQ_PRIORITY  # SCHED_FIFO of the UML guest's ksoftirqd
UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
UML_PACKAGES = "user-mode-linux kmod iproute2"

# Kernel modules loaded inside UML, relative to <modules>/<version>/kernel, in load order.
REQUIRED_MODULES = (
    "net/can/can.ko",
    "net/can/can-raw.ko",
    "net/can/can-bcm.ko",
    "drivers/net/can/dev/can-dev.ko",
    "drivers/net/can/vcan.ko",
)
# Loaded when present (can-gw for bus-level fault injection, vxcan for tunnel pairs).
OPTIONAL_MODULES = ("net/can/can-gw.ko", "drivers/net/can/vxcan.ko")

SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
_IFF_UP = 0x1
# Environment variables not carried into UML: shell bookkeeping that must not leak.
_ENV_SKIP = frozenset({"PWD", "OLDPWD", "SHLVL", "_", "NOTIFY_SOCKET", "LISTEN_FDS", "LISTEN_PID"})


class RunnerError(RuntimeError):
    """The runner could not run the command (message says what is missing or what broke)."""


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


def uml_binary() -> str:
    """Path of the UML kernel binary (``$TRUCK_HIL_UML`` or /usr/bin/linux.uml)."""
    return os.environ.get(UML_BINARY_ENV, UML_BINARY_DEFAULT)


def uml_missing() -> str | None:
    """What the UML path lacks on this host, or None if it can be tried."""
    binary = uml_binary()
    if not (os.path.isfile(binary) and os.access(binary, os.X_OK)):
        return (
            f"the User-Mode Linux kernel {binary} is missing "
            f"(install it with: apt-get install -y --no-install-recommends {UML_PACKAGES})"
        )
    for tool in ("ip", "insmod", "bash"):
        if _which_in_sbin(tool) is None:
            return f"the tool {tool!r} is missing (apt-get install -y {UML_PACKAGES})"
    try:
        version = uml_kernel_version(binary)
    except RunnerError as exc:
        return str(exc)
    moddir = UML_MODULES_ROOT / version / "kernel"
    for mod in REQUIRED_MODULES:
        if not (moddir / mod).is_file():
            return f"the UML kernel module {moddir / mod} is missing (reinstall user-mode-linux)"
    return None


def _which_in_sbin(tool: str) -> str | None:
    path = os.pathsep.join(
        [os.environ.get("PATH", ""), "/usr/local/sbin", "/usr/sbin", "/sbin", "/usr/bin", "/bin"]
    )
    return shutil.which(tool, path=path)


def uml_kernel_version(binary: str | None = None) -> str:
    """Kernel release of the UML binary (``linux.uml --version``), e.g. ``6.1.176``."""
    binary = binary or uml_binary()
    try:
        out = subprocess.run(
            [binary, "--version"], capture_output=True, text=True, timeout=10, check=False
        ).stdout.strip()
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RunnerError(f"cannot run {binary} --version: {exc}") from exc
    if not out:
        raise RunnerError(f"{binary} --version printed nothing (not a UML kernel?)")
    return out.split()[0]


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
        exe = _which_in_sbin(step[0])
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


class _Tail(threading.Thread):
    """Stream a file that another kernel (UML over hostfs) appends to, until stopped."""

    def __init__(self, path: Path, dst: BinaryIO, interval: float = 0.1) -> None:
        super().__init__(daemon=True)
        self.path, self.dst, self.interval = path, dst, interval
        self.done = threading.Event()
        self.start()

    def run(self) -> None:
        pos = 0
        while True:
            finished = self.done.is_set()
            try:
                with open(self.path, "rb") as f:
                    f.seek(pos)
                    while chunk := f.read(65536):
                        pos += len(chunk)
                        self.dst.write(chunk)
                    self.dst.flush()
            except FileNotFoundError:
                pass
            except (OSError, ValueError):
                return
            if finished:
                return
            self.done.wait(self.interval)

    def stop(self) -> None:
        self.done.set()
        self.join()


def _env_script(env: Mapping[str, str]) -> str:
    lines = []
    for key, value in sorted(env.items()):
        if key in _ENV_SKIP or not key.isidentifier() or not key.isascii():
            continue
        lines.append(f"export {key}={shlex.quote(value)}")
    return "\n".join(lines) + "\n"


def _init_script(d: Path, moddir: Path, vcans: Sequence[str], cwd: str, command: Sequence[str],
                 rt_throttle: bool = False, softirq_priority: int = SOFTIRQ_PRIORITY):
    q = shlex.quote
    # ksoftirqd delivers the vcan frames whenever softirqs are deferred to it; at SCHED_OTHER
    # it waits behind every SCHED_FIFO task (plant, daemon, solver), and a frame
    # stamped on time by the sender reaches the daemon's socket late. Measured in a 60 s
    # soak (2026-12-13): ksoftirqd/0 ran 1 181 times and waited 1.15 s on the run queue in
    # all, ~1 ms per run. Above the rig's priorities it delivers at once (a real-time
    # kernel's softirq / NAPI threads are raised the same way). 0 leaves it alone.
    softirq = "" if softirq_priority <= 0 else (
        f'for p in $(pgrep ksoftirqd); do chrt -f -p {int(softirq_priority)} "$p" '
        '>>"$D/setup.log" 2>&1 \\\n'
        '    || fail "raising ksoftirqd failed: $(tail -n1 "$D/setup.log")"; done\n')
    # The guest's real-time throttling (SCHED_FIFO tasks get at most 95 % of each second) cut
    # in at 42 s of a 90 s soak whose processes used ~45 % of the CPU ("sched: RT throttling
    # activated" in the guest's dmesg, 2026-12-13): it stalls the plant and the daemon (both
    # SCHED_FIFO) together. Likely cause, not measured apart: UML's clock runs on while the
    # host does not run UML, and that time is charged to the guest task that was current.
    # The guest is one CPU inside a host process: a runaway real-time task can hang only the
    # guest (the runner's timeout still kills it), so throttling is off unless asked for.
    throttle = "" if rt_throttle else (
        'echo -1 > /proc/sys/kernel/sched_rt_runtime_us 2>>"$D/setup.log" \\\n'
        '    || fail "disabling real-time throttling failed: $(tail -n1 "$D/setup.log")"\n')
    req = " ".join(q(m) for m in REQUIRED_MODULES)
    opt = " ".join(q(m) for m in OPTIONAL_MODULES)
    return f"""#!/bin/bash
# PID 1 inside User-Mode Linux, written by hil/vcan.py.
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
D={q(str(d))}
M={q(str(moddir))}
# halt -f (systemd-sysv or sysvinit); else sysrq power-off; else PID 1 exits and UML panics,
# which the host side tolerates once the rc file is written.
off() {{ halt -f 2>/dev/null || poweroff -f 2>/dev/null || echo o > /proc/sysrq-trigger; }}
fail() {{ echo "$*" > "$D/setup_error"; off; }}
mount -t proc proc /proc || fail "mount /proc failed"
mount -t sysfs sysfs /sys || fail "mount /sys failed"
mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm || fail "mount /dev/shm failed"
for m in {req}; do
    insmod "$M/$m" 2>>"$D/setup.log" || fail "insmod $M/$m failed: $(tail -n1 "$D/setup.log")"
done
for m in {opt}; do
    [ -f "$M/$m" ] && insmod "$M/$m" 2>>"$D/setup.log"
done
ip link set up dev lo || fail "ip link set up dev lo failed"
for v in {" ".join(q(v) for v in vcans)}; do
    ip link add dev "$v" type vcan 2>>"$D/setup.log" \\
        && ip link set up dev "$v" 2>>"$D/setup.log" \\
        || fail "creating $v failed: $(tail -n1 "$D/setup.log")"
done
{throttle}{softirq}cat /proc/uptime > "$D/ready"
(
    . "$D/env.sh"
    cd {q(cwd)} || exit 125
    exec {shlex.join(command)}
) > "$D/stdout" 2> "$D/stderr" < /dev/null
echo $? > "$D/rc.tmp" && mv "$D/rc.tmp" "$D/rc"
off
"""


MAX_MAP_COUNT = 1048576  # UML maps its guest memory page-wise: long runs exceed the default


def _raise_max_map_count(err: BinaryIO) -> None:
    """Raise the host's vm.max_map_count for UML (root), else warn: with the default 65530 UML
    SIGKILLs guest processes that grow past a few hundred MB ("UML ran out of memory on the host
    side", seen in a 10-minute soak)."""
    path = Path("/proc/sys/vm/max_map_count")
    try:
        if int(path.read_text()) >= MAX_MAP_COUNT:
            return
        path.write_text(str(MAX_MAP_COUNT))
    except (OSError, ValueError):
        err.write(b"truck-hil vcan-run: vm.max_map_count is low for UML; long runs may be killed "
                  b"(run: sysctl -w vm.max_map_count=1048576)\n")
        err.flush()


def _run_uml(
    command: Sequence[str],
    vcans: Sequence[str],
    timeout: float | None,
    mem: str,
    cwd: str,
    env: dict[str, str],
    out: BinaryIO,
    err: BinaryIO,
    rt_throttle: bool = False,
    softirq_priority: int = SOFTIRQ_PRIORITY,
    placement: uml_host.HostPlacement | None = None,
) -> RunResult:
    t0 = time.monotonic()
    placement = placement or uml_host.HostPlacement(None, 0)
    missing = uml_missing()
    if missing:
        return _fail(
            err,
            "uml",
            "this host's kernel has no SocketCAN and User-Mode Linux cannot be used: " + missing,
            0.0,
        )
    if cwd == "/dev/shm" or cwd.startswith(("/proc", "/sys", "/dev/shm/")):
        return _fail(err, "uml", f"working directory {cwd} is not visible inside UML", 0.0)
    _raise_max_map_count(err)
    for note in placement.notes:
        err.write(f"truck-hil vcan-run: {note}\n".encode())
        err.flush()
    binary = uml_binary()
    moddir = UML_MODULES_ROOT / uml_kernel_version(binary) / "kernel"
    base = os.environ.get("TRUCK_HIL_UML_TMPDIR", "/tmp")
    d = Path(tempfile.mkdtemp(prefix="truck-hil-uml.", dir=base))
    try:
        env = dict(env)
        env[RUNNER_ENV] = "uml"
        env[VCANS_ENV] = ",".join(vcans)
        (d / "env.sh").write_text(_env_script(env))
        init = d / "init"
        init.write_text(_init_script(d, moddir, vcans, cwd, command, rt_throttle,
                                     softirq_priority))
        init.chmod(0o755)
        (d / "umid").mkdir()
        argv = [
            binary,
            f"mem={mem}",
            "root=/dev/root",
            "rootfstype=hostfs",
            "rw",
            f"init={init}",
            f"uml_dir={d / 'umid'}",
            "con=null",
            "con0=fd:0,fd:1",
            "quiet",
            "loglevel=1",
        ]
        uml_env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
        shim, shim_problem = uml_shim.build()
        if shim is not None:
            uml_env["LD_PRELOAD"] = str(shim)
        uml_env["TMPDIR"] = "/dev/shm"  # UML's memory file; must be tmpfs
        tails = [_Tail(d / "stdout", out), _Tail(d / "stderr", err)]
        console = open(d / "console.log", "wb")  # noqa: SIM115 - closed below
        timed_out = interrupted = False
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=console,
                stderr=subprocess.STDOUT,
                env=uml_env,
                start_new_session=True,
                preexec_fn=lambda: uml_host.apply(placement),
            )
            previous = _terminate_as_interrupt()
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                timed_out = True
                _kill_group(proc)
            except KeyboardInterrupt:
                interrupted = True
                _kill_group(proc)
            finally:
                if previous is not None:
                    signal.signal(signal.SIGTERM, previous)
        finally:
            console.close()
            for t in tails:
                t.stop()
        wall = time.monotonic() - t0
        boot = _boot_seconds(d)
        if interrupted:
            return _fail(err, "uml", "interrupted (SIGINT/SIGTERM); UML killed", wall)
        if timed_out:
            return _fail(err, "uml", f"timed out after {timeout} s; UML killed", wall)
        setup_error = _read(d / "setup_error")
        if setup_error:
            return _fail(err, "uml", f"UML setup failed: {setup_error}", wall)
        rc_text = _read(d / "rc")
        if not rc_text.isdigit():
            tail = _read(d / "console.log")[-2000:]
            if shim_problem:
                tail += (
                    f"\n(the UML xstate shim was not used: {shim_problem}; UML 6.1 crashes "
                    "without it on hosts with AVX-512/AMX, see hil/uml_shim.py)"
                )
            return _fail(
                err,
                "uml",
                f"UML ended (host exit status {proc.returncode}) without the command's exit "
                f"status: it crashed or was killed. Console output:\n{tail}",
                wall,
            )
        return RunResult(int(rc_text), "uml", wall, boot_s=boot, host=placement)
    finally:
        if not os.environ.get("TRUCK_HIL_UML_KEEP"):
            shutil.rmtree(d, ignore_errors=True)


def _terminate_as_interrupt():
    """Make SIGTERM raise KeyboardInterrupt (so UML is killed, not orphaned); old handler."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait()


def _read(path: Path) -> str:
    try:
        return path.read_text(errors="replace").strip()
    except OSError:
        return ""


def _boot_seconds(d: Path) -> float | None:
    """UML uptime when the command started (first field of /proc/uptime inside), in s."""
    text = _read(d / "ready")
    try:
        return float(text.split()[0])
    except (IndexError, ValueError):
        return None
