"""The matchers' mutual check without numpy's column-wise argmax: the same answers as the
argmax it replaces, ties and degenerate shapes included."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.mapping import matching
from pipeline.mapping.matching import _unit, mutual_ratio_matches
from pipeline.nearest import mutual_best, mutual_by_argmax


def _descriptors(rng, n: int, high: int = 40) -> np.ndarray:
    """uint8 SIFT-like rows; a small value range makes near and exact ties common."""
    return rng.integers(0, high, (n, 128)).astype(np.uint8)


@pytest.mark.parametrize("seed", range(12))
def test_mutual_best_is_the_column_argmax_with_ties(seed):
    rng = np.random.default_rng(seed)
    n, m = (int(v) for v in rng.integers(1, 400, 2))
    a, b = _descriptors(rng, n, high=3), _descriptors(rng, m, high=3)
    k = min(n, m) // 3
    b[:k] = a[:k]  # exact duplicates across the two sets: tied similarities
    if n > 4:
        a[n // 2 :: 7] = a[0]  # and within a set: several rows reach one column's maximum
    if m > 4:
        b[m - 2 :] = 0  # all-zero descriptors: a column of equal similarities
    sim = _unit(a) @ _unit(b).T
    best_col = np.argmax(sim, axis=1)
    got = mutual_best(sim, best_col)
    assert got.dtype == bool and got.shape == (n,)
    assert np.array_equal(got, mutual_by_argmax(sim, best_col))


def test_mutual_best_degenerate_shapes():
    assert mutual_best(np.zeros((0, 5), np.float32), np.zeros(0, np.int64)).shape == (0,)
    one_col = np.array([[0.2], [0.9], [0.9]], np.float32)
    assert mutual_best(one_col, np.zeros(3, np.int64)).tolist() == [False, True, False]
    one_row = np.array([[0.1, 0.7, 0.7]], np.float32)
    assert mutual_best(one_row, np.array([1])).tolist() == [True]


@pytest.mark.parametrize("seed", range(6))
def test_mapping_matcher_gives_the_matches_it_gave_before(seed, monkeypatch):
    """The matcher of map building: the same pairs as with the column-wise argmax, on
    SIFT-sized sets with duplicated descriptors."""
    rng = np.random.default_rng(100 + seed)
    n, m = (int(v) for v in rng.integers(200, 2100, 2))
    a, b = _descriptors(rng, n), _descriptors(rng, m)
    k = min(n, m) // 4
    b[:k] = a[:k]
    b[k : k + 10] = b[k - 10 : k]  # one descriptor twice in a photo
    d1, d2 = _unit(a), _unit(b)
    got = mutual_ratio_matches(d1.copy(), d2.copy(), 0.8, 0.7)
    monkeypatch.setattr(matching, "mutual_best", mutual_by_argmax)
    want = mutual_ratio_matches(d1.copy(), d2.copy(), 0.8, 0.7)
    assert len(want) >= k // 2  # the duplicates match: the comparison is not vacuous
    assert np.array_equal(got, want)
