"""hil/uml_guest.py: the guest's init script and how the runner reads what the guest left
behind (host-only: UML is not booted here; tests/hil/test_vcan.py boots it)."""

from __future__ import annotations

from pathlib import Path

from controller.realtime import SOFTIRQ_PRIORITY
from hil import uml_guest as G


def _script(**kw) -> str:
    return G._init_script(Path("/tmp/g d"), Path("/m"), ["vcan0", "vcan1"], "/work",
                          ["python", "-c", "print(1)"], **kw)


def test_the_init_script_raises_ksoftirqd_and_lifts_throttling_unless_told():
    default = _script()
    assert f"chrt -f -p {SOFTIRQ_PRIORITY} " in default
    assert "echo -1 > /proc/sys/kernel/sched_rt_runtime_us" in default
    kept = _script(rt_throttle=True, softirq_priority=0)
    assert "chrt" not in kept and "sched_rt_runtime_us" not in kept
    assert "D='/tmp/g d'" in default and "for v in vcan0 vcan1; do" in default
    assert "exec python -c 'print(1)'" in default


def test_the_environment_script_skips_shell_bookkeeping_and_quotes_values():
    text = G._env_script({"A": "1 2", "PWD": "/x", "B-C": "y", "Z": "it's"})
    assert text.splitlines() == ["export A='1 2'", "export Z='it'\"'\"'s'"]


def _ended(tmp_path: Path, **files: str) -> Path:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    return tmp_path


def test_the_commands_exit_status_and_boot_time_are_read_from_the_guests_files(tmp_path):
    d = _ended(tmp_path, rc="3\n", ready="2.25 0.50\n")
    got = G._guest_result(d, G._UmlExit(0), 4.0, None, None)
    assert got == G.GuestRun(3, 4.0, boot_s=2.25)


def test_each_runner_failure_says_what_happened(tmp_path):
    d = _ended(tmp_path, rc="0")
    assert "interrupted" in G._guest_result(d, G._UmlExit(None, interrupted=True), 1.0, 5.0,
                                            None).failure
    timed = G._guest_result(d, G._UmlExit(None, timed_out=True), 5.1, 5.0, None)
    assert timed.returncode is None and timed.failure == "timed out after 5.0 s; UML killed"
    (d / "setup_error").write_text("insmod /m/vcan.ko failed\n")
    setup = G._guest_result(d, G._UmlExit(0), 1.0, None, None)
    assert setup.failure == "UML setup failed: insmod /m/vcan.ko failed"


def test_a_guest_without_an_exit_status_crashed_and_its_console_is_quoted(tmp_path):
    d = _ended(tmp_path, **{"console.log": "Kernel panic - not syncing\n"})
    got = G._guest_result(d, G._UmlExit(-11), 2.0, None, "no cc")
    assert got.returncode is None and "host exit status -11" in got.failure
    assert "Kernel panic" in got.failure and "xstate shim was not used: no cc" in got.failure
