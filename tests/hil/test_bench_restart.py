"""truck-hil bench restart: the report's shape and that it measured real restarts."""

from __future__ import annotations

import argparse

from hil.benchmarks import restart as R


def test_bench_restart_reports_both_methods_side_by_side():
    rep = R.run(argparse.Namespace(controller="passive", restarts=2, rounds=1))
    assert set(rep["cases"]) == {"spawn", "forkserver"}
    for m, c in rep["cases"].items():
        assert c["restart"]["n"] == 2 and c["cold_start_s"] > 0.0
        # a restart is a new process that imports (spawn) or forks (forkserver) and builds
        assert 0.0 < c["restart"]["p50_s"] <= c["restart"]["max_s"] < 120.0, (m, c)
        assert c["solver_rss_kb"] > 1000, (m, c)
    assert rep["cases"]["forkserver"]["forkserver_rss_kb"] > 1000
    assert "forkserver_rss_kb" not in rep["cases"]["spawn"]
    assert rep["ratio_restart_p50"] == (rep["cases"]["spawn"]["restart"]["p50_s"]
                                        / rep["cases"]["forkserver"]["restart"]["p50_s"])
    text = R.format_report(rep)
    assert "spawn / forkserver" in text and "forkserver" in text.splitlines()[3]
