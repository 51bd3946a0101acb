"""hil/benchmarks/wakeup_floor.py: the machine's floor beside the daemon in `bench loop`."""

from __future__ import annotations

import argparse

from hil.benchmarks import loop as bench


def _args(**kw) -> argparse.Namespace:
    base = dict(seconds=0.5, controllers="passive", fifo="off", priority=50,
                interface="virtual", channel=None, speculative="on", executor="process",
                source="thread", busy_poll="0", pin="off", floor="on")
    base.update(kw)
    return argparse.Namespace(**base)


def test_bench_loop_runs_the_floor_in_the_same_run_and_compares_each_case_with_it():
    """Two floor cases (echo, echo after a pipe round trip) run on the same source and bus as
    the daemon; every state is echoed; the daemon, which does strictly more on the same path
    (decode, checks, solver, encode), is slower than its floor at the median, and each case
    names the floor it is compared with: the one with a pipe for the solver process, the bare
    one inline."""
    report = bench.run(_args(executor="all"))
    by = {(c["controller"], c["executor"]): c for c in report["cases"]}
    assert set(by) == {("floor", "echo"), ("floor+pipe", "echo"), ("passive", "process"),
                       ("passive", "thread"), ("passive", "inline")}
    bare, pipe = by["floor", "echo"], by["floor+pipe", "echo"]
    for f in (bare, pipe):
        assert f["states_sent"] == 100 and f["cycles"] >= 90, f["cycles"]
        assert 4.0 < f["period"]["p50_ms"] < 6.0
        # latency = the source's burst of five frames + the echo's pickup + one send
        assert f["latency"]["p50_ms"] >= f["source_burst"]["p50_ms"]
    assert bare["roundtrip"]["n"] == 0 and pipe["roundtrip"]["n"] >= 90
    proc, inline = by["passive", "process"], by["passive", "inline"]
    assert proc["floor"] == "floor+pipe" and inline["floor"] == "floor"
    for c, f in ((proc, pipe), (inline, bare)):
        assert c["latency_from_source"]["p50_ms"] > f["latency"]["p50_ms"]
        assert c["latency_p50_vs_floor"] > 1.0
        assert abs(c["latency_p99_over_floor_ms"] - (c["latency_from_source"]["p99_ms"]
                                                     - f["latency"]["p99_ms"])) < 1e-9
    text = bench.format_report(report)
    assert "vs floor+pipe" in text and "floor+pipe" in text


def test_bench_loop_floor_off_runs_the_daemon_cases_only():
    report = bench.run(_args(seconds=0.3, floor="off"))
    assert [c["controller"] for c in report["cases"]] == ["passive"]
    assert "floor" not in report["cases"][0]
