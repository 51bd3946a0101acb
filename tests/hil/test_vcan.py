"""The vcan runner and real SocketCAN behaviour.

Two kinds of tests:
* ``vcan`` tests need a real ``vcan0`` (they run inside User-Mode Linux via
  ``scripts/test.sh``): two python-can sockets, kernel timestamps, CAN FD, receive buffers,
  and the integrity of vector registers across threads inside UML.
* host tests boot the runner themselves (about 2 s each): exit status, cwd, environment,
  separate stdout/stderr, can-utils inside, timeout and setup failures (125), and the
  messages given where SocketCAN or UML is missing.
"""

from __future__ import annotations

import errno
import io
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from hil import vcan as runner
from tests.conftest import require_vcan

TRUCK_HIL = Path(sys.executable).with_name("truck-hil")


def _bus(channel: str, **kw) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, **kw)


# ----------------------------------------------------------------- on a real vcan0 (in UML)


def test_frames_cross_between_two_sockets_with_kernel_timestamps(vcan0):
    with _bus(vcan0) as tx, _bus(vcan0) as rx:
        msgs = [
            can.Message(arbitration_id=0x18FF0127, is_extended_id=True, data=bytes([i] * 8))
            for i in range(5)
        ]
        t_send = time.time()
        for m in msgs:
            tx.send(m)
        time.sleep(0.3)  # received later: the kernel stamp must be the arrival, not the read
        got = [rx.recv(timeout=1.0) for _ in msgs]
        assert all(g is not None for g in got)
        assert [g.arbitration_id for g in got] == [0x18FF0127] * 5
        assert [bytes(g.data) for g in got] == [bytes(m.data) for m in msgs]
        assert all(g.is_extended_id for g in got)
        stamps = np.array([g.timestamp for g in got])
        assert np.all(np.diff(stamps) >= 0)
        assert abs(stamps[0] - t_send) < 0.1, "timestamp is not the kernel receive time"
        assert tx.recv(timeout=0.05) is None, "own frames must not be echoed by default"


def test_can_fd_frame_64_bytes(vcan0):
    with _bus(vcan0, fd=True) as tx, _bus(vcan0, fd=True) as rx:
        payload = bytes(range(64))
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True,
                            bitrate_switch=True, data=payload))
        got = rx.recv(timeout=1.0)
        assert got is not None and got.is_fd and bytes(got.data) == payload


def test_raised_receive_buffer_keeps_an_unpaced_burst(vcan0):
    n = 2000
    with _bus(vcan0) as tx, _bus(vcan0) as rx:
        default = rx.socket.getsockopt(runner.socket.SOL_SOCKET, runner.socket.SO_RCVBUF)
        size = runner.set_receive_buffer(rx.socket, 8 << 20)
        if os.geteuid() == 0:
            assert size >= 8 << 20 > default  # SO_RCVBUFFORCE ignores rmem_max
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x200, is_extended_id=False,
                                data=i.to_bytes(2, "little")))
        seen = []
        while (m := rx.recv(timeout=0.5)) is not None:
            seen.append(int.from_bytes(m.data, "little"))
        assert seen == list(range(n))
    with pytest.raises(ValueError, match="positive"):
        runner.set_receive_buffer(rx.socket, 0)


def test_missing_interface_is_named(vcan0):
    why = runner.vcan_unavailable_reason("vcan9")
    assert why is not None and "'vcan9' does not exist" in why and "ip link add" in why


def test_vector_state_survives_threads_and_page_faults(vcan0):
    """UML restores each thread's full XSAVE state (see hil/uml_shim.py): numpy results computed
    in several threads at once, with page faults from fresh arrays, equal the serial ones."""
    rng = np.random.default_rng(1)
    mats = [rng.standard_normal((120, 120)) for _ in range(4)]
    expected = [np.linalg.solve(m, m.sum(axis=1)) for m in mats]
    text = ("truck-hil " * 500).encode()
    errors: list[str] = []

    def work(k: int) -> None:
        for _ in range(30):
            big = np.ones(1 << 17) * (k + 1)  # fresh pages -> page faults under UML
            x = np.linalg.solve(mats[k], mats[k].sum(axis=1))
            if not np.allclose(x, expected[k]) or big.sum() != (k + 1) * (1 << 17):
                errors.append(f"thread {k}: wrong result")
            if text.find(b"hil x") != -1 or text.count(b"truck") != 500:
                errors.append(f"thread {k}: string search wrong")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert np.allclose(expected[0], np.ones(120))


# ----------------------------------------------------------------- host: the runner itself


def _runner_possible() -> str | None:
    if runner.socketcan_error() is None:
        if not runner.interface_exists("vcan0") and os.geteuid() != 0:
            return "host has SocketCAN but no vcan0 and we are not root"
        return None
    return runner.uml_missing()


@pytest.fixture
def runner_available():
    why = _runner_possible()
    if why:
        require_vcan(reason=f"vcan runner unavailable: {why}")


def test_runner_keeps_exit_status_cwd_env_and_separate_streams(tmp_path, runner_available):
    script = (
        'echo "cwd=$PWD"; echo "foo=$TRUCK_HIL_TEST_FOO"; echo "runner=$TRUCK_HIL_VCAN_RUNNER"; '
        'echo "py=$(command -v python)"; echo to-stderr >&2; '
        "if command -v candump >/dev/null; then "
        "candump -L vcan0 > cap.log & sleep 0.5; cansend vcan0 123#DEADBEEF; sleep 0.3; "
        "kill %1; wait; fi; exit 7"
    )
    env = dict(os.environ, TRUCK_HIL_TEST_FOO="a b $c 'q'", PYTHONUNBUFFERED="1")
    res = subprocess.run(
        [str(TRUCK_HIL), "vcan-run", "--", "bash", "-c", script],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode == 7, res.stderr
    assert f"cwd={tmp_path}\n" in res.stdout
    assert "foo=a b $c 'q'\n" in res.stdout
    assert "runner=uml" in res.stdout or "runner=native" in res.stdout
    assert f"py={shutil.which('python', path=env['PATH']) or ''}\n" in res.stdout  # same PATH
    assert "to-stderr" in res.stderr and "to-stderr" not in res.stdout
    if shutil.which("candump"):
        assert "vcan0 123#DEADBEEF" in (tmp_path / "cap.log").read_text()


def test_runner_timeout_gives_125_and_a_message(runner_available):
    out, err = io.BytesIO(), io.BytesIO()
    t0 = time.monotonic()
    res = runner.run(["sleep", "600"], timeout=8.0, stdout=out, stderr=err)
    assert res.returncode == runner.EXIT_RUNNER_ERROR == 125
    assert time.monotonic() - t0 < 60
    assert b"timed out after 8.0 s" in err.getvalue()


def test_runner_setup_failure_is_reported(runner_available):
    if runner.choose_mode() != "uml":
        pytest.skip("setup failures inside UML only happen in UML mode")
    err = io.BytesIO()
    res = runner.run(["true"], vcans=["lo"], stdout=io.BytesIO(), stderr=err)
    assert res.returncode == 125
    assert b"UML setup failed: creating lo failed" in err.getvalue()


def test_uml_guest_scheduling_for_the_rig_unless_asked(runner_available):
    """Inside UML (hil/uml_guest.py ``_init_script``): the guest's real-time throttling is off
    (``--rt-throttle`` keeps it) and ksoftirqd, which delivers vcan frames, runs SCHED_FIFO
    70 above the rig (``--softirq-priority 0`` leaves it at SCHED_OTHER)."""
    if runner.choose_mode() != "uml":
        pytest.skip("the guest's scheduling is set only in UML mode")
    script = ("cat /proc/sys/kernel/sched_rt_runtime_us; "
              "for p in $(pgrep ksoftirqd); do chrt -p $p; done")
    for extra, throttle, policy in (
            ([], "-1", ("SCHED_FIFO", "priority: 70")),
            (["--rt-throttle", "--softirq-priority", "0"], "950000", ("SCHED_OTHER", ": 0"))):
        res = subprocess.run([str(TRUCK_HIL), "vcan-run", "--vcans", "", *extra, "--", "bash",
                              "-c", script], capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        lines = res.stdout.strip().splitlines()
        assert lines[0] == throttle, (extra, res.stdout)
        assert len(lines) >= 3 and all(p in res.stdout for p in policy), (extra, res.stdout)
    res = subprocess.run([str(TRUCK_HIL), "vcan-run", "--softirq-priority", "100", "--", "true"],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 125 and "--softirq-priority must be 0-99, got 100" in res.stderr


def test_missing_uml_binary_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setenv(runner.UML_BINARY_ENV, str(tmp_path / "linux.uml"))
    err = io.BytesIO()
    res = runner.run(["true"], mode="uml", stdout=io.BytesIO(), stderr=err)
    assert res.returncode == 125
    msg = err.getvalue().decode()
    assert "linux.uml is missing" in msg and "apt-get install" in msg and "user-mode-linux" in msg


def test_cli_without_command_is_an_error(capsys):
    from hil.cli import main

    assert main(["vcan-run", "--"]) == 125
    assert "no command given" in capsys.readouterr().err


def test_no_can_kernel_message_skip_and_ci_failure(monkeypatch):
    fake = OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol")
    monkeypatch.setattr(runner, "socketcan_error", lambda: fake)
    why = runner.vcan_unavailable_reason("vcan0")
    assert why is not None
    assert "errno 97 EAFNOSUPPORT" in why and "CONFIG_CAN" in why
    assert "truck-hil vcan-run -- .venv/bin/python -m pytest -m vcan" in why
    monkeypatch.setenv(runner.UML_BINARY_ENV, "/nonexistent/linux.uml")
    why = runner.vcan_unavailable_reason("vcan0")
    assert "but the User-Mode Linux kernel /nonexistent/linux.uml is missing" in why

    with pytest.raises(pytest.skip.Exception, match="EAFNOSUPPORT"):
        require_vcan(env={}, reason=why)
    with pytest.raises(pytest.fail.Exception, match="failing instead of skipping.*EAFNOSUPPORT"):
        require_vcan(env={"CI": "true"}, reason=why)
    with pytest.raises(pytest.fail.Exception):
        require_vcan(env={runner.RUNNER_ENV: "uml"}, reason=why)


def test_this_hosts_diagnosis_is_consistent():
    exc = runner.socketcan_error()
    why = runner.vcan_unavailable_reason("vcan0")
    if exc is not None:
        assert why is not None and f"errno {exc.errno}" in why
    elif not runner.interface_exists("vcan0"):
        assert why is not None and "does not exist" in why


def test_native_mode_creates_a_missing_vcan_and_keeps_exit_status(vcan0):
    """The SocketCAN-host path (here exercised inside UML, where we are root)."""
    if os.geteuid() != 0:
        pytest.skip("creating a vcan needs root")
    name = "vcan7"
    out, err = io.BytesIO(), io.BytesIO()
    try:
        script = f'cat /sys/class/net/{name}/operstate; echo "$TRUCK_HIL_VCANS"; echo e >&2; exit 3'
        res = runner.run(["sh", "-c", script], vcans=[name], mode="native", stdout=out,
                         stderr=err)
        assert res.returncode == 3 and res.mode == "native"
        assert out.getvalue().decode().split() == ["unknown", name]  # vcan: no carrier state
        assert err.getvalue() == b"e\n"
        assert runner.interface_is_up(name)
        again = runner.run(["true"], vcans=[name], mode="native", stdout=out, stderr=err)
        assert again.returncode == 0  # an existing interface is simply used
    finally:
        subprocess.run(["ip", "link", "del", "dev", name], check=False)
