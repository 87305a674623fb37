"""Joining a fragmented reconstruction.

The study's 259 photos fell apart into 14 models because windowed matching never linked
the pieces. When the mapper returns several models (or leaves photos out), we
1. re-match across the fragments' boundaries: every photo outside the largest model is
   matched with its most similar photos inside it (global descriptors) and with its
   capture-order neighbours over a doubled window, skipping pairs already matched;
2. join every fragment whose photos' verified matches with the largest model's photos link
   enough 3D points of both (point_join.py): a similarity moves it onto the largest model;
3. continue the largest model with those matches: the incremental mapper registers the
   other fragments' photos into it one by one and bundle-adjusts, which aligns and merges
   them in one frame (their old poses are not needed: they come from the same matches),
   and retriangulates across the seams of the joined ones.
The number of models left afterwards is reported as it is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

Pair = tuple[int, int]


@dataclass
class MergeReport:
    fragments_before: int
    fragments_after: int
    registered_before: int
    registered_after: int
    pairs_added: int
    verified_added: int
    rounds: int
    # fragments joined through the 3D points their matches link (point_join.py)
    joined_by_points: list[dict] = field(default_factory=list)

    def to_json(self) -> dict:
        return dict(self.__dict__)


def boundary_pairs(
    names: Sequence[str],
    main: set[str],
    similarity: np.ndarray | None,
    already: set[Pair],
    k: int = 8,
    window: int = 30,
) -> list[Pair]:
    """Pairs linking photos outside the main model to photos inside it."""
    inside = np.array([n in main for n in names])
    out: set[Pair] = set()
    n = len(names)
    for i in np.flatnonzero(~inside):
        lo, hi = max(0, i - window), min(n, i + window + 1)
        for j in range(lo, hi):
            if j != i and inside[j]:
                out.add((min(i, j), max(i, j)))
        if similarity is not None and inside.any():
            s = np.where(inside, similarity[i], -np.inf)
            top = np.argsort(-s)[:k]
            for j in top:
                if np.isfinite(s[j]):
                    out.add((min(int(i), int(j)), max(int(i), int(j))))
    return sorted(out - already)
