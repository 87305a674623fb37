"""Which photo pairs to match.

Photos are indexed in capture order (file-name order). Pairs are (i, j) with i < j.
- windowed: each photo with the next `window` photos (the study's sequential matching);
- retrieval: each photo with its `k` most similar photos outside the window (loop closure);
- exhaustive: every pair, used when the set is small enough that it is cheap.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

Pair = tuple[int, int]


class PairMode(StrEnum):
    WINDOWED = "windowed"
    WINDOWED_RETRIEVAL = "windowed+retrieval"
    EXHAUSTIVE = "exhaustive"


@dataclass(frozen=True)
class PairOptions:
    mode: PairMode = PairMode.WINDOWED_RETRIEVAL
    # Each photo with the next 8 (the study's 15 matched 57% more pairs): on full-1's first
    # 300 photos both gave one model of every photo, 48.7k against 48.8k points and the
    # same camera error (0.85 / 0.77 cm median, 3.1 cm p95) in 112 s of matching against
    # 152 s; retrieval covers the loops (bench_mapping.py --parts speed).
    window: int = 8
    retrieval_k: int = 5  # loop-closure candidates per photo
    # Fragment merging re-matches a photo outside the main model with the main model's
    # photos this close in capture order (merge.boundary_pairs), twice the study's window.
    boundary_window: int = 30
    # Below this many photos exhaustive matching costs about as much as windowed +
    # retrieval and is never worse, so small sets use it.
    exhaustive_below: int = 40


def windowed_pairs(n: int, window: int) -> set[Pair]:
    return {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + window))}


def exhaustive_pairs(n: int) -> set[Pair]:
    return {(i, j) for i in range(n) for j in range(i + 1, n)}


def retrieval_pairs(
    similarity: np.ndarray, k: int, exclude_within: int = 0, min_score: float = -1.0
) -> set[Pair]:
    """Top-k partners of every photo by global-descriptor similarity, skipping partners
    closer than `exclude_within` in capture order (the window already matches those)."""
    n = len(similarity)
    sim = np.array(similarity, dtype=np.float32, copy=True)
    idx = np.arange(n)
    near = np.abs(idx[:, None] - idx[None, :]) <= exclude_within
    sim[near] = -np.inf
    out: set[Pair] = set()
    if n < 2 or k <= 0:
        return out
    kk = min(k, n - 1)
    top = np.argpartition(-sim, kk - 1, axis=1)[:, :kk]
    for i in range(n):
        for j in top[i]:
            if np.isfinite(sim[i, j]) and sim[i, j] > min_score and i != j:
                out.add((min(i, int(j)), max(i, int(j))))
    return out


def select_pairs(n: int, options: PairOptions, similarity: np.ndarray | None) -> list[Pair]:
    if options.mode == PairMode.EXHAUSTIVE or n < options.exhaustive_below:
        return sorted(exhaustive_pairs(n))
    pairs = windowed_pairs(n, options.window)
    if options.mode == PairMode.WINDOWED_RETRIEVAL:
        if similarity is None:
            raise ValueError("windowed+retrieval pairs need the retrieval similarity")
        pairs |= retrieval_pairs(similarity, options.retrieval_k, exclude_within=options.window)
    return sorted(pairs)
