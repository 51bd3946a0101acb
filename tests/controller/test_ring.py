"""controller/ring.py: the one ring of float samples (the daemon's and the plant node's)."""

from __future__ import annotations

import numpy as np
import pytest

from controller.ring import Ring


def test_a_ring_keeps_the_newest_samples_oldest_first():
    r = Ring(5)
    assert len(r) == 0 and r.values().size == 0
    for i in range(3):
        r.put(float(i))
    assert len(r) == 3 and r.values().tolist() == [0.0, 1.0, 2.0]
    for i in range(3, 12):
        r.append(float(i))  # the same as put
    assert len(r) == 5 and r.values().tolist() == [7.0, 8.0, 9.0, 10.0, 11.0]
    assert r.i == 12


def test_a_full_ring_wraps_exactly_at_its_size():
    r = Ring(4)
    for i in range(4):
        r.put(float(i))
    assert r.values().tolist() == [0.0, 1.0, 2.0, 3.0]
    r.put(4.0)
    assert r.values().tolist() == [1.0, 2.0, 3.0, 4.0]


def test_values_are_a_copy_and_the_ring_is_an_array():
    r = Ring(3)
    r.put(3.0)
    v = r.values()
    v[0] = -1.0
    assert r.values().tolist() == [3.0]
    assert np.asarray(r).tolist() == [3.0]
    assert np.asarray(r, dtype=np.float32).dtype == np.float32


def test_a_numpy_integer_size_is_an_integer():
    assert len(Ring(np.int64(2)).buf) == 2


def test_the_buffer_is_written_at_creation():
    # NaN everywhere, not a lazily zeroed allocation: the pages are touched before the run
    r = Ring(1 << 12)
    assert np.isnan(r.buf).all()


@pytest.mark.parametrize("size", [0, -3, 2.5, True, "8"])
def test_a_bad_size_is_refused_by_name(size):
    with pytest.raises(ValueError, match="ring size"):
        Ring(size)
