"""`truck-hil bench loop` (hil/benchmarks/loop.py): report structure on a short run."""

from __future__ import annotations

import argparse

import pytest

from hil.benchmarks import loop as bench


def test_bench_loop_short_run_report():
    args = argparse.Namespace(seconds=0.5, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None, speculative="on")
    report = bench.run(args)
    (case,) = report["cases"]
    assert case["controller"] == "passive" and case["states_sent"] == 100
    # every state is answered unless the machine stalls; how many is timing, not behaviour
    assert 0 < case["cycles"] <= case["states_sent"]
    for what in ("latency", "period", "solve", "roundtrip", "ipc_overhead"):
        assert case[what]["n"] > 0 and case[what]["p50_ms"] <= case[what]["max_ms"]
    assert 4.0 < case["period"]["p50_ms"] < 6.0
    assert case["backend"] == "python-can"  # virtual bus: no raw back end
    # the cycle's parts (request sent, answer back, command on the bus) and the pickup's
    # (queue read, decode) are measured per state and add up: medians within their sum
    for part in ("cycle_pre", "cycle_post", "pickup_read", "decode"):
        assert case[part]["n"] > 0 and case[part]["p50_ms"] >= 0.0, part
    assert case["cycle_pre"]["p50_ms"] <= case["cycle"]["p50_ms"]
    assert case["cycle_post"]["p50_ms"] <= case["cycle"]["p50_ms"]
    assert case["decode"]["p50_ms"] <= case["pickup"]["p50_ms"] + 1e-9
    text = bench.format_report(report)
    assert "latency" in text and "passive" in text and "decode" in text


def test_bench_loop_executor_all_adds_inline_only_where_allowed():
    args = argparse.Namespace(seconds=0.3, controllers="passive,constant", fifo="off",
                              floor="off", priority=50, interface="virtual", channel=None,
                              speculative="on", executor="all", source="thread", busy_poll="0")
    cases = bench.run(args)["cases"]
    got = {(c["controller"], c["executor"]) for c in cases}
    assert got == {(n, e) for n in ("passive", "constant") for e in ("process", "thread",
                                                                     "inline")}
    inline = [c for c in cases if c["executor"] == "inline"]
    assert all(0 < c["cycles"] <= c["states_sent"] for c in inline)  # ran (count: timing)


def test_bench_loop_source_in_its_own_process_and_thread_executor():
    """--source process: the states come from another process over a socket pair (no shared
    GIL); --executor thread; the report splits receive into source burst and pickup."""
    args = argparse.Namespace(seconds=0.5, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None, speculative="on",
                              executor="thread", source="process", busy_poll="0")
    (case,) = bench.run(args)["cases"]
    assert case["source"] == "process" and case["executor"] == "thread"
    assert case["states_sent"] == 100 and 0 < case["cycles"] <= 100
    for what in ("latency", "pickup", "source_burst", "source_late", "solve_cpu"):
        assert case[what]["n"] > 0, what
    # receive = source burst + pickup, state by state: the medians add up within noise
    assert case["pickup"]["p50_ms"] <= case["receive"]["p50_ms"] + 1e-9
    assert case["stale_skipped"] >= 0


def test_bench_loop_pin_puts_the_loop_and_the_source_on_cpus_of_their_own():
    """--pin both: the same case unpinned and pinned; pinned, the loop thread reports the
    last CPU as its affinity and the source (its own process) ran on the first."""
    import os

    cpus = bench.pin_cpus()
    if cpus is None:
        pytest.skip(f"--pin needs two CPUs, this one may use {sorted(os.sched_getaffinity(0))}")
    args = argparse.Namespace(seconds=0.3, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None, speculative="on",
                              executor="inline", source="process", busy_poll="0", pin="both")
    free, pinned = bench.run(args)["cases"]
    assert free["pinned"] is None and len(free["affinity"]) == len(os.sched_getaffinity(0))
    assert pinned["pinned"] == {"source_cpu": cpus[0], "daemon_cpu": cpus[1]}
    assert pinned["affinity"] == [cpus[1]]
    assert 0 < pinned["cycles"] <= pinned["states_sent"]
    # a thread source is this thread, pinned for the run: its CPUs are given back after it
    before = os.sched_getaffinity(0)
    args.source, args.pin = "thread", "on"
    (case,) = bench.run(args)["cases"]
    assert case["pinned"] and 0 < case["cycles"] <= case["states_sent"]
    assert os.sched_getaffinity(0) == before


def test_bench_loop_preview_both_runs_each_case_with_and_without_profiles():
    args = argparse.Namespace(seconds=0.5, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None, speculative="on",
                              preview="both")
    report = bench.run(args)
    off, on = report["cases"]
    assert (off["preview"], on["preview"]) == (False, True)
    # 100 states, a profile after states 0, 40, 80: every one decoded by the daemon's wire
    assert on["preview_counts"].get("profiles") == 3 and not off["preview_counts"]
    assert "latency_p99_vs_passive" not in on  # its own passive baseline is itself
    assert "road preview 5 Hz (3 profiles)" in bench.format_report(report)


def test_bench_loop_timing_both_runs_the_default_and_the_fast_timing():
    """--timing both: each case at dbc.timing's default and at FAST_TIMING (the daemon's
    deadline and actuation delay, and its solver budget), each against its own passive."""
    from dbc.timing import DEFAULT_TIMING, FAST_TIMING

    args = argparse.Namespace(seconds=0.3, controllers="passive,constant", fifo="off",
                              priority=50, floor="off", interface="virtual", channel=None,
                              speculative="on", timing="both")
    report = bench.run(args)
    got = {(c["controller"], c["timing"]): c for c in report["cases"]}
    assert set(got) == {(n, t) for n in ("passive", "constant") for t in ("default", "fast")}
    for name in ("passive", "constant"):
        d, f = got[name, "default"], got[name, "fast"]
        assert d["deadline_ms"] == 1e3 * DEFAULT_TIMING.deadline
        assert d["actuation_delay_ms"] == 1e3 * DEFAULT_TIMING.actuation_delay
        assert f["deadline_ms"] == 1e3 * FAST_TIMING.deadline
        assert f["actuation_delay_ms"] == 1e3 * FAST_TIMING.actuation_delay
        assert 0 < f["cycles"] <= f["states_sent"]
    assert "timing fast (tau_c 2.5 ms)" in bench.format_report(report)
    assert bench.timing_overrides("fast")["controller"]["time_budget"] == bench.FAST_TIME_BUDGET
    with pytest.raises(ValueError, match="timing must be"):
        bench.timing_overrides("slow")


def test_bench_loop_custom_timing_reaches_the_daemon_and_bad_ones_are_refused():
    """--timing TAU_C:DEADLINE[:BUDGET] (ms): the daemon's actuation delay, deadline and solver
    budget; a timing the cycle cannot hold is refused naming the value."""
    args = argparse.Namespace(seconds=0.3, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None,
                              speculative="on", timing="3.75:3")
    (case,) = bench.run(args)["cases"]
    assert case["actuation_delay_ms"] == pytest.approx(3.75)
    assert case["deadline_ms"] == pytest.approx(3.0) and case["timing"] == "3.75:3"
    assert bench.timing_overrides("3.75:3")["controller"]["time_budget"] == pytest.approx(2e-3)
    assert bench.custom_timing("4:3.5:1.2") == pytest.approx((4e-3, 3.5e-3, 1.2e-3))
    for bad in ("3:3.75", "6:4", "3.75", "a:b", "2:1.5:1.5", "3:0.5"):
        with pytest.raises(ValueError, match=f"timing must be.*got '{bad}'"):
            bench.custom_timing(bad)
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    assert parser.parse_args(["--timing", "3.75:3:2"]).timing == "3.75:3:2"
    assert parser.parse_args(["--timing", "fast"]).timing == "fast"
    with pytest.raises(SystemExit):
        parser.parse_args(["--timing", "6:4"])
