"""The long-run buffers: a ring keeps the latest rows in order, a table keeps every row."""

from __future__ import annotations

import numpy as np
import pytest

from ctr_common.runtime.buffers import FloatRing, RowTable


def test_ring_keeps_the_latest_rows_oldest_first():
    r = FloatRing(5)
    assert len(r) == 0 and r.values().shape == (0,)
    for v in range(3):
        r.append(v)
    assert r.values().tolist() == [0, 1, 2]
    for v in range(3, 12):
        r.append(v)
    assert len(r) == 5 and r.values().tolist() == [7, 8, 9, 10, 11]
    two = FloatRing(3, 2)
    for v in range(4):
        two.append(v, 10 * v)
    assert two.values().tolist() == [[1, 10], [2, 20], [3, 30]]
    r.clear()
    assert len(r) == 0
    with pytest.raises(ValueError, match="has 2 numbers, got 1"):
        two.append(1.0)


def test_table_keeps_every_row_across_blocks_and_rows_can_be_filled_later():
    t = RowTable(3, block=4)
    for k in range(10):
        assert t.append([k, 2 * k, np.nan]) == k
    t.set(5, [5, 10, 55])
    a = t.array()
    assert a.shape == (10, 3) and a[:, 0].tolist() == list(range(10))
    assert a[5, 2] == 55 and np.isnan(a[4, 2]) and np.isnan(a[6, 2])
    with pytest.raises(IndexError):
        t.set(10, [0, 0, 0])
    assert RowTable(2).array().shape == (0, 2)


@pytest.mark.parametrize("args", [(0,), (3, 0)])
def test_sizes_below_one_are_refused(args):
    with pytest.raises(ValueError, match=">= 1"):
        FloatRing(*args)
