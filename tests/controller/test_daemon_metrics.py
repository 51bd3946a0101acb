"""controller/daemon/metrics.py: the per-episode worst list on the loop's own clock."""

from __future__ import annotations

import time

import numpy as np

from controller.daemon.metrics import Worst


def test_worst_keeps_the_largest_value_of_each_episode_on_the_loop_clock():
    """Values within 1 s (loop time) are one episode and only its largest stays; k distinct
    episodes are kept largest first, each with its own loop time and state number, and the
    wall time in the summary is loop time + the offset."""
    rng = np.random.default_rng(4)
    w = Worst(k=3, episode_s=1.0)
    # 6 stalls 2 s apart, each a run of 20 states 5 ms apart whose delay peaks mid-run
    peaks = [0.030, 0.110, 0.020, 0.090, 0.070, 0.100]
    for e, peak in enumerate(peaks):
        for j in range(20):
            t = 100.0 + 2.0 * e + 0.005 * j
            value = peak * (1.0 - abs(j - 10) / 10.0) + 1e-4 * rng.random()
            w.offer(value, 1000 * e + j, t)
    out = w.summary(wall_offset=1.7e9)
    assert [e["seq64"] // 1000 for e in out] == [1, 5, 3]  # the three largest episodes
    assert [e["seq64"] % 1000 for e in out] == [10, 10, 10]  # each at its own peak
    assert abs(out[0]["ms"] - 110.0) < 0.2
    for e in out:
        t_peak = 100.0 + 2.0 * (e["seq64"] // 1000) + 0.05
        assert abs(e["wall"] - (1.7e9 + t_peak)) < 1e-3
    # once k episodes are kept, a smaller value is one comparison and changes nothing
    assert abs(w.floor * 1e3 - out[-1]["ms"]) < 1e-3
    w.offer(0.001, 99, 500.0)
    assert len(w.items) == 3 and 99 not in [e["seq64"] for e in w.summary(0.0)]


def test_worst_summary_defaults_to_wall_time_of_a_monotonic_loop_clock():
    w = Worst()
    w.offer(0.05, 7, time.monotonic())
    (e,) = w.summary()
    assert abs(e["wall"] - time.time()) < 0.5 and e["seq64"] == 7
