"""controller/daemon/worker/pipe.py: the records between the loop and the solver process, packed
and unpacked (tables; the preview's bit-for-bit crossing is test_daemon_worker_preview.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.daemon.worker.pipe import (
    ANSWER_BYTES,
    ERROR,
    FAIL_BYTES,
    K_ANS,
    K_FAIL,
    K_READY,
    K_STOP,
    OK,
    REQUEST_BYTES,
    SKIPPED,
    STOP_RECORD,
    RequestEncoder,
    answer_fields,
    answer_record,
    fail_record,
    fail_text,
    ready_info,
    ready_record,
    request_fields,
    request_ids,
    skipped_record,
)
from controller.daemon.worker.spec import NO_STALL, STALL_BLOCK, STALL_SLOW
from plant.state import N_STATES, Measurement


@pytest.mark.parametrize("rid,s64,u,solve_s,cpu_s,status", [
    (0, 0, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0, OK),
    (7, 2**40 + 3, (1500.25, -3999.5, 1e-300, -0.0), 0.0042, 0.0031, OK),
    (2**62, -1, (math.nan, 0.0, 0.0, 0.0), 1.5, math.nan, ERROR),
    (3, 255, (math.inf, -math.inf, 2.0**-1074, 1.0), 0.0, 0.0, SKIPPED),
])
def test_an_answer_record_carries_its_fields_bit_for_bit(rid, s64, u, solve_s, cpu_s, status):
    data = answer_record(rid, s64, u, solve_s, cpu_s, status)
    assert len(data) == ANSWER_BYTES and data[0] == K_ANS
    got = answer_fields(data)
    assert got is not None
    g_rid, g_s64, g_u, g_dt, g_cpu, g_status = got
    assert (g_rid, g_s64, g_status) == (rid, s64, status)
    # bit for bit, NaN and signed zero included
    assert np.array(g_u + (g_dt, g_cpu)).tobytes() == np.array(u + (solve_s, cpu_s)).tobytes()


@pytest.mark.parametrize("data", [
    b"", bytes([K_READY]) + b'{"ts": 0.005}', bytes([K_FAIL]) + b"ValueError: x",
    answer_record(1, 2, (0.0,) * 4, 0.0, 0.0, OK)[:-1],  # one byte short
    answer_record(1, 2, (0.0,) * 4, 0.0, 0.0, OK) + b"\0",  # one byte long
    bytes([K_STOP]) + bytes(ANSWER_BYTES - 1),  # right length, not an answer
])
def test_anything_but_an_answer_record_is_not_read_as_one(data):
    assert answer_fields(data) is None


def test_a_skipped_answer_names_its_request_with_zero_forces():
    assert answer_fields(skipped_record(41, 1041)) == (41, 1041, (0.0,) * 4, 0.0, 0.0, SKIPPED)


@pytest.mark.parametrize("rid,s64,t,speed,budget,stall", [
    (0, 0, 0.0, 0.0, 0.0, NO_STALL), (12, 2**33, 1.7e9 + 0.005, 19.4, 0.0035, STALL_SLOW),
    (2**62, -5, -1.0, 40.0, math.inf, STALL_BLOCK)])
def test_a_request_record_carries_the_state(rid, s64, t, speed, budget, stall):
    x = np.random.default_rng(rid % 97).normal(0.0, 1.0, N_STATES)
    enc = RequestEncoder()
    n = enc.encode(rid, s64, Measurement(t=t, x=x, speed=speed), budget, stall)
    data = bytes(enc.buf[:n])
    assert n == REQUEST_BYTES and request_ids(data) == (rid, s64)
    g_rid, g_s64, g_t, g_speed, g_budget, g_stall, xs = request_fields(data)
    assert (g_rid, g_s64, g_t, g_speed, g_budget, g_stall) == (rid, s64, t, speed, budget, stall)
    assert np.array(xs).tobytes() == x.tobytes()


def test_the_stop_record_is_a_request_sized_stop():
    assert len(STOP_RECORD) == REQUEST_BYTES and STOP_RECORD[0] == K_STOP
    assert set(STOP_RECORD[1:]) == {0}


@pytest.mark.parametrize("info,want", [
    ({}, {}), ({"ts": 0.005, "tau_c": 0.01}, {"ts": 0.005, "tau_c": 0.01})])
def test_ready_carries_the_design_timing(info, want):
    data = ready_record(info)
    assert data[0] == K_READY and ready_info(data) == want


@pytest.mark.parametrize("data", [bytes([K_READY]), bytes([K_READY]) + b"{not json",
                                  bytes([K_READY]) + b"\xff\xfe"])
def test_ready_without_readable_timing_says_none(data):
    assert ready_info(data) == {}


@pytest.mark.parametrize("exc,want", [
    (ValueError("controller 'x' is unknown"), "ValueError: controller 'x' is unknown"),
    (KeyboardInterrupt(), "KeyboardInterrupt: "),
    (RuntimeError("é" * 3), "RuntimeError: ééé"),
])
def test_fail_carries_why_the_build_failed(exc, want):
    data = fail_record(exc)
    assert data[0] == K_FAIL and fail_text(data) == want


def test_a_long_build_error_is_cut_to_fail_bytes():
    data = fail_record(RuntimeError("x" * 10_000))
    assert len(data) == 1 + FAIL_BYTES
    assert fail_text(data) == ("RuntimeError: " + "x" * 10_000)[:FAIL_BYTES]
    # a multi-byte character cut in half is replaced, not an error
    # ("RuntimeError: a" is 15 bytes, each é 2: the cut falls inside the 1993rd)
    cut = fail_text(fail_record(RuntimeError("a" + "é" * 5000)))
    assert cut == "RuntimeError: a" + "é" * 1992 + "\ufffd"
