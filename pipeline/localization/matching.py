"""Retrieval of candidate map photos and 2D-3D matching against them (pure functions).

Descriptors are compared as COLMAP does: uint8 / 512 is a unit-length RootSIFT vector, the
distance is the angle between two of them, accepted when below `max_distance` and below
`max_ratio` times the second-best angle (Lowe's ratio test), and kept only when mutual
(the query keypoint is also the map keypoint's best match).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.localization.index import MapIndex, bow_vector, vlad_vector
from pipeline.nearest import mutual_best


@dataclass(frozen=True)
class MatchOptions:
    max_ratio: float = 0.8
    max_distance: float = 0.7  # radians, COLMAP's default
    cross_check: bool = True


@dataclass
class Matches:
    """Query keypoint index -> map point index, with the descriptor angle."""

    query_idx: np.ndarray  # (m,) int64
    point_idx: np.ndarray  # (m,) int64 into MapIndex.points
    distance: np.ndarray  # (m,) float32
    per_image: dict[int, int]  # candidate photo -> matches kept there

    @staticmethod
    def empty() -> Matches:
        return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32), {})


def to_unit(desc_u8: np.ndarray) -> np.ndarray:
    return desc_u8.astype(np.float32) * (1.0 / 512.0)


def retrieve(
    index: MapIndex, desc_u8: np.ndarray, k: int, method: str = "vocab"
) -> list[tuple[int, float]]:
    """Top-k map photos by cosine similarity of bag-of-words ("vocab"), VLAD ("vlad") or
    the sum of both ("both"): [(photo index, score)], best first."""
    scores = np.zeros(index.num_images, np.float32)
    if method in ("vocab", "both"):
        scores += index.bow @ bow_vector(desc_u8, index.vocab, index.idf)
    if method in ("vlad", "both"):
        scores += index.vlad @ vlad_vector(desc_u8, index.vlad_words)
    k = min(k, len(scores))
    top = np.argpartition(-scores, k - 1)[:k]
    top = top[np.argsort(-scores[top])]
    return [(int(i), float(scores[i])) for i in top]


def _match_block(
    q: np.ndarray, d: np.ndarray, opts: MatchOptions
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual ratio-test matches between query descriptors q (n) and map descriptors d (m)."""
    if len(q) == 0 or len(d) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32)
    sim = q @ d.T
    rows = np.arange(len(q))
    first = np.argmax(sim, axis=1)
    s1 = sim[rows, first]
    mutual = mutual_best(sim, first) if opts.cross_check else None
    # Second best: mask the best in place (cheaper than a partition of every row).
    sim[rows, first] = -2.0
    s2 = np.max(sim, axis=1)
    d1 = np.arccos(np.clip(s1, -1.0, 1.0))
    d2 = np.arccos(np.clip(s2, -1.0, 1.0))
    ok = (d1 < opts.max_distance) & (d1 < opts.max_ratio * d2)
    if mutual is not None:
        ok &= mutual
    qi = rows[ok]
    return qi.astype(np.int64), first[ok].astype(np.int64), d1[ok].astype(np.float32)


def match_images(
    index: MapIndex, desc_u8: np.ndarray, images: list[int], opts: MatchOptions
) -> Matches:
    """Match the query against each candidate photo's 3D-point keypoints."""
    q = to_unit(desc_u8)
    qs, ps, ds = [], [], []
    per_image: dict[int, int] = {}
    for i in images:
        sl = index.image_slice(i)
        qi, mj, dist = _match_block(q, to_unit(index.image_desc(i)), opts)
        qs.append(qi)
        ps.append(index.point_idx[sl][mj].astype(np.int64))
        ds.append(dist)
        per_image[i] = len(qi)
    if not qs:
        return Matches.empty()
    return Matches(np.concatenate(qs), np.concatenate(ps), np.concatenate(ds), per_image)


@dataclass
class TopTwo:
    """Per query descriptor, its best and second-best similarity within a set of map points,
    the best point, and whether that point's own best query is this descriptor (mutual)."""

    s1: np.ndarray  # (n,) float32, -2 where the set was empty
    s2: np.ndarray
    best: np.ndarray  # (n,) int64 point index
    mutual: np.ndarray  # (n,) bool


def candidate_points(index: MapIndex, images: list[int]) -> np.ndarray:
    """The 3D points seen in the candidate photos, each once (sorted)."""
    if not images:
        return np.zeros(0, np.int64)
    return np.unique(np.concatenate([index.point_idx[index.image_slice(i)] for i in images]))


def top_two(index: MapIndex, desc_u8: np.ndarray, points: np.ndarray) -> TopTwo:
    """Compare the query with the mean descriptors of `points`."""
    n = len(desc_u8)
    if len(points) == 0 or n == 0:
        neg = np.full(n, -2.0, np.float32)
        return TopTwo(neg, neg.copy(), np.zeros(n, np.int64), np.zeros(n, bool))
    q = to_unit(desc_u8)
    d = index.point_desc[points].astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    sim = q @ d.T
    rows = np.arange(n)
    first = np.argmax(sim, axis=1)
    s1 = sim[rows, first]
    mutual = mutual_best(sim, first)
    if sim.shape[1] > 1:
        sim[rows, first] = -2.0
        s2 = np.max(sim, axis=1)
    else:
        s2 = np.full(n, -2.0, np.float32)
    return TopTwo(s1, s2, points[first].astype(np.int64), mutual)


def merge_top_two(parts: list[TopTwo], opts: MatchOptions) -> Matches:
    """Combine the top-two of disjoint point sets (one per worker) exactly, then apply the
    ratio test, the distance limit and the mutual check."""
    s1 = np.stack([p.s1 for p in parts])  # (parts, n)
    s2 = np.stack([p.s2 for p in parts])
    win = np.argmax(s1, axis=0)
    cols = np.arange(s1.shape[1])
    b1 = s1[win, cols]
    # Second best overall: the winner's own second, or the best of any other part.
    others = s1.copy()
    others[win, cols] = -2.0
    b2 = np.maximum(s2[win, cols], others.max(axis=0))
    best = np.stack([p.best for p in parts])[win, cols]
    mutual = np.stack([p.mutual for p in parts])[win, cols]
    d1 = np.arccos(np.clip(b1, -1.0, 1.0))
    d2 = np.arccos(np.clip(b2, -1.0, 1.0))
    ok = (b1 > -2.0) & (d1 < opts.max_distance) & (d1 < opts.max_ratio * d2)
    if opts.cross_check:
        ok &= mutual
    qi = np.nonzero(ok)[0]
    return Matches(qi.astype(np.int64), best[ok], d1[ok].astype(np.float32), {})


def match_points(
    index: MapIndex, desc_u8: np.ndarray, opts: MatchOptions, block: int = 20000
) -> Matches:
    """Direct 2D-3D matching against every map point's mean descriptor (the alternative to
    retrieval; measured in the benchmark). Blocks keep the similarity matrix small."""
    q = to_unit(desc_u8)
    n = len(q)
    best = np.full(n, -2.0, np.float32)
    second = np.full(n, -2.0, np.float32)
    arg = np.zeros(n, np.int64)
    for start in range(0, len(index.point_desc), block):
        d = to_unit(index.point_desc[start : start + block])
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        sim = q @ d.T
        if sim.shape[1] >= 2:
            two = np.argpartition(-sim, 1, axis=1)[:, :2]
        else:
            two = np.zeros((n, 2), np.int64)
        rows = np.arange(n)
        for c in (two[:, 0], two[:, 1]) if sim.shape[1] >= 2 else (two[:, 0],):
            s = sim[rows, c]
            better = s > best
            second = np.where(better, best, np.maximum(second, s))
            arg = np.where(better, start + c, arg)
            best = np.where(better, s, best)
    d1 = np.arccos(np.clip(best, -1, 1))
    d2 = np.arccos(np.clip(second, -1, 1))
    ok = (d1 < opts.max_distance) & (d1 < opts.max_ratio * d2)
    qi = np.nonzero(ok)[0]
    return Matches(qi.astype(np.int64), arg[ok], d1[ok].astype(np.float32), {})


def merge(parts: list[Matches]) -> Matches:
    """One correspondence per query keypoint and per map point, the closest kept: the same
    3D point seen in several candidates must not vote several times in RANSAC."""
    parts = [p for p in parts if len(p.query_idx)]
    if not parts:
        return Matches.empty()
    per_image: dict[int, int] = {}
    for p in parts:
        per_image.update(p.per_image)
    q = np.concatenate([p.query_idx for p in parts])
    pt = np.concatenate([p.point_idx for p in parts])
    d = np.concatenate([p.distance for p in parts])
    order = np.argsort(d, kind="stable")
    q, pt, d = q[order], pt[order], d[order]
    _, first_q = np.unique(q, return_index=True)
    keep = np.zeros(len(q), bool)
    keep[first_q] = True
    q, pt, d = q[keep], pt[keep], d[keep]
    order = np.argsort(d, kind="stable")
    q, pt, d = q[order], pt[order], d[order]
    _, first_p = np.unique(pt, return_index=True)
    keep = np.zeros(len(q), bool)
    keep[first_p] = True
    return Matches(q[keep], pt[keep], d[keep], per_image)
