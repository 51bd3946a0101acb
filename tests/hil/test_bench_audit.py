"""truck-hil bench audit: the report's shape, and that both audits read the same logs."""

from __future__ import annotations

import argparse

import pytest

from hil.benchmarks import audit as B


def test_bench_audit_measures_both_audits_on_the_same_logs():
    rep = B.run(argparse.Namespace(seconds="2,6", rounds=1))
    assert set(rep["cases"]) == {"whole", "stream"}
    for s, n in (("2s", 400), ("6s", 1200)):
        w, st = rep["cases"]["whole"][s], rep["cases"]["stream"][s]
        # the same healthy log: every state answered, the same frames, in both audits
        assert w["states"] == st["states"] == n and w["ok"] and st["ok"]
        assert w["frames"] == st["frames"] > 6 * n
        for x in (w, st):
            assert x["frames_per_s_p50"] > 0 and x["rss_peak_mb"] > 20  # numpy, can, cantools
    assert rep["ratio_speed_stream_over_whole"] == pytest.approx(
        rep["cases"]["stream"]["6s"]["frames_per_s_p50"]
        / rep["cases"]["whole"]["6s"]["frames_per_s_p50"])
    assert "stream / whole speed" in B.format_report(rep)


def test_bench_audit_refuses_bad_lengths():
    with pytest.raises(SystemExit, match="--seconds short,long"):
        B.run(argparse.Namespace(seconds="6,2", rounds=1))
    with pytest.raises(SystemExit, match="two numbers"):
        B.run(argparse.Namespace(seconds="a,b", rounds=1))
