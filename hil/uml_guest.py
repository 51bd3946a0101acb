"""A command inside a User-Mode Linux guest: the ``uml`` mode of :mod:`hil.vcan` (described
there). Here: what the UML path needs on this host (:func:`uml_missing`), the guest's files and
its PID 1 script (:func:`_init_script`), the boot with the command's output streamed back while
it runs, and what it returned (:func:`run_guest`). The guest's place on the host (CPU, host
SCHED_FIFO) is :mod:`hil.uml_host`'s, the AVX-512/AMX ptrace shim :mod:`hil.uml_shim`'s.
"""

from __future__ import annotations

import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from controller import realtime
from hil import uml_host, uml_shim

UML_BINARY_ENV = "TRUCK_HIL_UML"
UML_BINARY_DEFAULT = "/usr/bin/linux.uml"
UML_MODULES_ROOT = Path("/usr/lib/uml/modules")
UML_PACKAGES = "user-mode-linux kmod iproute2"
SOFTIRQ_PRIORITY = realtime.SOFTIRQ_PRIORITY  # SCHED_FIFO of the UML guest's ksoftirqd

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

# Environment variables not carried into UML: shell bookkeeping that must not leak.
_ENV_SKIP = frozenset({"PWD", "OLDPWD", "SHLVL", "_", "NOTIFY_SOCKET", "LISTEN_FDS", "LISTEN_PID"})
MAX_MAP_COUNT = 1048576  # UML maps its guest memory page-wise: long runs exceed the default


class RunnerError(RuntimeError):
    """The runner could not run the command (message says what is missing or what broke)."""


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
        if which_in_sbin(tool) is None:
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


def which_in_sbin(tool: str) -> str | None:
    """``tool`` on PATH or in the sbin directories (root's tools), or None."""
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


def _softirq_step(softirq_priority: int) -> str:
    """Init-script lines raising the guest's ksoftirqd to SCHED_FIFO ``softirq_priority``."""
    # ksoftirqd delivers the vcan frames whenever softirqs are deferred to it; at SCHED_OTHER
    # it waits behind every SCHED_FIFO task (plant, daemon, solver), and a frame
    # stamped on time by the sender reaches the daemon's socket late. Measured in a 60 s
    # soak (2026-12-13): ksoftirqd/0 ran 1 181 times and waited 1.15 s on the run queue in
    # all, ~1 ms per run. Above the rig's priorities it delivers at once (a real-time
    # kernel's softirq / NAPI threads are raised the same way). 0 leaves it alone.
    if softirq_priority <= 0:
        return ""
    return (f'for p in $(pgrep ksoftirqd); do chrt -f -p {int(softirq_priority)} "$p" '
            '>>"$D/setup.log" 2>&1 \\\n'
            '    || fail "raising ksoftirqd failed: $(tail -n1 "$D/setup.log")"; done\n')


def _throttle_step(rt_throttle: bool) -> str:
    """Init-script lines turning the guest's real-time throttling off (unless kept)."""
    # The guest's real-time throttling (SCHED_FIFO tasks get at most 95 % of each second) cut
    # in at 42 s of a 90 s soak whose processes used ~45 % of the CPU ("sched: RT throttling
    # activated" in the guest's dmesg, 2026-12-13): it stalls the plant and the daemon (both
    # SCHED_FIFO) together. Likely cause, not measured apart: UML's clock runs on while the
    # host does not run UML, and that time is charged to the guest task that was current.
    # The guest is one CPU inside a host process: a runaway real-time task can hang only the
    # guest (the runner's timeout still kills it), so throttling is off unless asked for.
    if rt_throttle:
        return ""
    return ('echo -1 > /proc/sys/kernel/sched_rt_runtime_us 2>>"$D/setup.log" \\\n'
            '    || fail "disabling real-time throttling failed: $(tail -n1 "$D/setup.log")"\n')


def _init_script(d: Path, moddir: Path, vcans: Sequence[str], cwd: str, command: Sequence[str],
                 rt_throttle: bool = False, softirq_priority: int = SOFTIRQ_PRIORITY) -> str:
    """The guest's PID 1: mounts, modules, lo and the vcans, the real-time steps, then the
    command with its output and exit status in files of ``d`` (hostfs), and power-off."""
    q = shlex.quote
    softirq = _softirq_step(softirq_priority)
    throttle = _throttle_step(rt_throttle)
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


@dataclass(frozen=True)
class GuestRun:
    """What :func:`run_guest` gave: the command's exit status (None if the runner failed:
    ``failure`` says why), the wall time and the guest's boot time in s."""

    returncode: int | None
    wall_s: float
    boot_s: float | None = None
    failure: str = ""


def run_guest(
    command: Sequence[str],
    vcans: Sequence[str],
    timeout: float | None,
    mem: str,
    cwd: str,
    env: Mapping[str, str],
    out: BinaryIO,
    err: BinaryIO,
    rt_throttle: bool = False,
    softirq_priority: int = SOFTIRQ_PRIORITY,
    placement: uml_host.HostPlacement | None = None,
) -> GuestRun:
    """Boot UML with the init script running ``command`` (environment ``env``) with the vcans
    ``vcans`` up; its exit status or why the runner failed. Notes on the placement go to
    ``err``, the command's output to ``out`` / ``err`` while it runs."""
    t0 = time.monotonic()
    placement = placement or uml_host.HostPlacement(None, 0)
    refusal = _uml_refusal(cwd)
    if refusal:
        return GuestRun(None, 0.0, failure=refusal)
    _raise_max_map_count(err)
    for note in placement.notes:
        err.write(f"truck-hil vcan-run: {note}\n".encode())
        err.flush()
    binary = uml_binary()
    moddir = UML_MODULES_ROOT / uml_kernel_version(binary) / "kernel"
    base = os.environ.get("TRUCK_HIL_UML_TMPDIR", "/tmp")
    d = Path(tempfile.mkdtemp(prefix="truck-hil-uml.", dir=base))
    try:
        init = _write_guest(d, moddir, vcans, cwd, command, env, rt_throttle, softirq_priority)
        shim, shim_problem = uml_shim.build()
        ended = _boot(_uml_argv(binary, mem, init, d), _uml_env(shim), d, out, err, timeout,
                      placement)
        return _guest_result(d, ended, time.monotonic() - t0, timeout, shim_problem)
    finally:
        if not os.environ.get("TRUCK_HIL_UML_KEEP"):
            shutil.rmtree(d, ignore_errors=True)


def _uml_refusal(cwd: str) -> str | None:
    """Why the command cannot run in UML here (UML missing, cwd not visible), or None."""
    missing = uml_missing()
    if missing:
        return "this host's kernel has no SocketCAN and User-Mode Linux cannot be used: " + missing
    if cwd == "/dev/shm" or cwd.startswith(("/proc", "/sys", "/dev/shm/")):
        return f"working directory {cwd} is not visible inside UML"
    return None


def _write_guest(d: Path, moddir: Path, vcans: Sequence[str], cwd: str, command: Sequence[str],
                 env: Mapping[str, str], rt_throttle: bool, softirq_priority: int) -> Path:
    """The guest's files in ``d``: env.sh (the command's environment ``env``), the init script
    and the UML state directory; returns the init script's path."""
    (d / "env.sh").write_text(_env_script(env))
    init = d / "init"
    init.write_text(_init_script(d, moddir, vcans, cwd, command, rt_throttle, softirq_priority))
    init.chmod(0o755)
    (d / "umid").mkdir()
    return init


def _uml_argv(binary: str, mem: str, init: Path, d: Path) -> list[str]:
    """The UML kernel's command line: hostfs root, our init, console on fds 0/1, quiet."""
    return [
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


def _uml_env(shim: Path | None) -> dict[str, str]:
    """The UML kernel's host environment: ours, with the xstate shim preloaded (if built) and
    TMPDIR on tmpfs."""
    uml_env = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    if shim is not None:
        uml_env["LD_PRELOAD"] = str(shim)
    uml_env["TMPDIR"] = "/dev/shm"  # UML's memory file; must be tmpfs
    return uml_env


@dataclass(frozen=True)
class _UmlExit:
    """How the UML kernel process ended: its host exit status, and whether we killed it."""

    returncode: int | None
    timed_out: bool = False
    interrupted: bool = False


def _boot(argv: list[str], uml_env: dict[str, str], d: Path, out: BinaryIO, err: BinaryIO,
          timeout: float | None, placement: uml_host.HostPlacement) -> _UmlExit:
    """Run UML (console to ``d``/console.log, the command's output streamed to ``out`` /
    ``err``) until it ends, ``timeout`` s pass or SIGINT/SIGTERM comes (then it is killed)."""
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
    return _UmlExit(proc.returncode, timed_out, interrupted)


def _guest_result(d: Path, ended: _UmlExit, wall: float, timeout: float | None,
                  shim_problem: str | None) -> GuestRun:
    """The command's exit status from ``d``/rc, or the runner's failure: killed, setup failed
    inside the guest, or UML ended without the status (crashed; its console quoted)."""
    boot = _boot_seconds(d)
    if ended.interrupted:
        return GuestRun(None, wall, failure="interrupted (SIGINT/SIGTERM); UML killed")
    if ended.timed_out:
        return GuestRun(None, wall, failure=f"timed out after {timeout} s; UML killed")
    setup_error = _read(d / "setup_error")
    if setup_error:
        return GuestRun(None, wall, failure=f"UML setup failed: {setup_error}")
    rc_text = _read(d / "rc")
    if not rc_text.isdigit():
        tail = _read(d / "console.log")[-2000:]
        if shim_problem:
            tail += (
                f"\n(the UML xstate shim was not used: {shim_problem}; UML 6.1 crashes "
                "without it on hosts with AVX-512/AMX, see hil/uml_shim.py)"
            )
        return GuestRun(None, wall, failure=(
            f"UML ended (host exit status {ended.returncode}) without the command's exit "
            f"status: it crashed or was killed. Console output:\n{tail}"))
    return GuestRun(int(rc_text), wall, boot_s=boot)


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
