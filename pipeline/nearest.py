"""The mutual check of a descriptor matcher, without numpy's slow column-wise argmax.

A matcher keeps a pair (i, j) when j is row i's nearest column and i is column j's nearest
row. The second half is usually written `np.argmax(sim, axis=0)[j] == i`, but numpy's
argmax along axis 0 of a C-ordered matrix walks it column by column: on a 2048 x 2048
float32 similarity matrix it took 38 ms of CPU, against 1 ms for `max` along the same axis
and 15 ms for the matrix product itself (numpy 2.4, one core). `max` along axis 0 answers
the same question: a whole window pair of map building then takes 37 instead of 96 ms
(bench/bench_matching.py, bench/results/matching.json).
"""

from __future__ import annotations

import numpy as np


def mutual_best(sim: np.ndarray, best_col: np.ndarray) -> np.ndarray:
    """(n,) bool: whether row i is the nearest row of its own nearest column `best_col[i]`
    in the (n, m) similarity matrix `sim`. Exactly `np.argmax(sim, axis=0)[best_col] ==
    np.arange(n)`, ties included (they go to the first row, as np.argmax's do)."""
    n = sim.shape[0]
    if n == 0:
        return np.zeros(0, bool)
    rows = np.arange(n)
    col_max = sim.max(axis=0)
    mutual = sim[rows, best_col] == col_max[best_col]
    # Ties (identical descriptors): a column reached by several rows belongs to the first.
    at_max = sim == col_max
    ties = np.flatnonzero(np.count_nonzero(at_max, axis=0) > 1)
    if len(ties):
        first = np.full(sim.shape[1], -1, np.int64)
        first[ties] = np.argmax(at_max[:, ties], axis=0)
        tied = mutual & (first[best_col] >= 0)
        mutual[tied] = rows[tied] == first[best_col[tied]]
    return mutual


def mutual_by_argmax(sim: np.ndarray, best_col: np.ndarray) -> np.ndarray:
    """The same check written with the column-wise argmax: what `mutual_best` replaced,
    kept as the reference its tests and bench/bench_matching.py compare it with."""
    return np.argmax(sim, axis=0)[best_col] == np.arange(sim.shape[0])
