"""hil.stats: the one percentile schema, checked against numpy computed independently."""

from __future__ import annotations

import numpy as np
import pytest

from hil.stats import binned_percentiles, percentiles, percentiles_ms, plain_keys, unit_stats


def test_percentiles_match_numpy_and_drop_non_finite_samples():
    rng = np.random.default_rng(3)
    x = rng.exponential(1e-3, 999)
    got = percentiles(np.r_[x, np.nan, np.inf], 2.0)
    assert got["n"] == 999
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        assert got[key] == pytest.approx(2.0 * np.percentile(x, q), rel=1e-12)
    assert got["max"] == pytest.approx(2.0 * x.max())


def test_empty_samples_give_none_but_the_count():
    assert percentiles([]) == {"n": 0, "p50": None, "p99": None, "p999": None, "max": None}


def test_unit_stats_puts_the_unit_in_every_key_but_n():
    x = [0.001, 0.002, 0.004]
    got = unit_stats(x, "ms", 1e3)
    assert set(got) == {"n", "p50_ms", "p99_ms", "p999_ms", "max_ms"}
    assert got["p50_ms"] == pytest.approx(2.0)
    assert got["max_ms"] == pytest.approx(4.0)
    assert plain_keys(got) == percentiles_ms(x)


def test_plain_keys_keeps_only_the_keys_present():
    assert plain_keys({"n": 2, "p50_ms": 1.0, "max_ms": 3.0}) == {"n": 2, "p50": 1.0, "max": 3.0}


def test_binned_percentiles_equal_numpy_on_the_bin_centres():
    rng = np.random.default_rng(11)
    step = 0.1
    x = rng.gamma(2.0, 1.0, 5000)
    bins = np.floor(x / step).astype(int)
    counts = np.bincount(bins)
    centres = np.minimum((bins + 0.5) * step, x.max())
    got = binned_percentiles(counts, step, x.size, float(x.max()), scale=1e3)
    assert got["n"] == x.size
    for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        assert got[key] == pytest.approx(1e3 * np.percentile(centres, q), rel=1e-12)
    assert got["max"] == pytest.approx(1e3 * x.max())
