"""Feature matching and geometric verification as Ray tasks over chunks of pairs.

Matching is the bottleneck of map building on CPU (94% of the study's time). COLMAP's CPU
matcher takes ~0.3 s for two 2k-feature photos on one core; the same mutual-nearest-
neighbour + ratio test written as one float32 matrix product takes a few tens of
milliseconds (BLAS), so we match in numpy with COLMAP's criteria (angle between RootSIFT
descriptors, max distance 0.7 rad, ratio 0.8, cross check) and verify with COLMAP's own
two-view geometry estimator. Tasks only compute; the driver writes every match and
two-view geometry into the database once (`write_to_database`), never many writers.

A pair whose raw matches are fewer than the inliers it needs (`required_inliers`) is not
verified: its inliers cannot exceed its matches, so it would be stored as failed anyway.
Most pairs are such pairs (photos 4+ apart in the walk need 50 inliers, and most window and
retrieval partners share only chance matches), and a failing RANSAC runs all its trials:
on 780 window pairs of a rendered room they were 60% of verification time.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from pipeline import parallel
from pipeline.nearest import mutual_best

Pair = tuple[int, int]


@dataclass(frozen=True)
class MatchOptions:
    max_ratio: float = 0.8
    max_distance: float = 0.7  # radians between descriptors, as COLMAP's SIFT matcher
    min_num_inliers: int = 15
    # Photos far apart in capture order must agree on more inliers: on the rendered scene
    # half of the verified non-neighbour pairs with 15-35 inliers joined photos that see
    # nothing in common (a fundamental matrix fitted to a few dozen chance matches); from
    # 50 on, 5 of 232 were left (full-1's first 75 photos, docs/map_bundle.md "Wrong pairs"). Neighbours in the
    # walk (gap <= near_gap) overlap by construction and keep COLMAP's 15.
    min_num_inliers_far: int = 50
    near_gap: int = 3
    ransac_max_error: float = 4.0  # px
    # COLMAP's 10000 trials are spent on pairs that do not overlap (their RANSAC never
    # reaches its confidence). 2000 changed no pair's verdict on 150 pairs of full-1 and
    # cut verification from 27.5 to 16.5 ms a pair (one core); 1000 lost inliers on 2.
    ransac_max_trials: int = 2000
    seed: int = 0
    # Verify only pairs with at least as many raw matches as the inliers they need (the
    # module's doc); False verifies every pair with min_num_inliers matches (the matcher
    # before, kept for the benchmark's side-by-side row). Same verdicts either way.
    skip_hopeless: bool = True


@dataclass
class PairResult:
    i: int
    j: int
    matches: np.ndarray  # (M, 2) uint32 indices into the two photos' keypoints
    geometry: object | None  # pycolmap.TwoViewGeometry, None if too few matches
    num_inliers: int


def _unit(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return d


def mutual_ratio_matches(
    d1: np.ndarray, d2: np.ndarray, max_ratio: float, max_distance: float
) -> np.ndarray:
    """Indices (M, 2) of descriptor pairs that are each other's nearest neighbour, pass the
    ratio test on angles and are closer than `max_distance` radians. Inputs: unit rows."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), np.uint32)
    s = d1 @ d2.T
    rows = np.arange(len(d1))
    j_best = np.argmax(s, axis=1)
    best = s[rows, j_best]
    mutual = mutual_best(s, j_best)
    s[rows, j_best] = -np.inf
    second = s.max(axis=1)
    a_best = np.arccos(np.clip(best, -1.0, 1.0))
    a_second = np.arccos(np.clip(second, -1.0, 1.0))
    ok = mutual & (a_best <= max_distance) & (a_best < max_ratio * np.maximum(a_second, 1e-9))
    return np.stack([rows[ok], j_best[ok]], axis=1).astype(np.uint32)


def match_chunk(
    pairs: list[Pair],
    keypoints: Sequence[np.ndarray],
    descriptors: Sequence[np.ndarray],
    cameras: Sequence[object],
    options: MatchOptions,
    required: Sequence[int] | None = None,
) -> list[PairResult]:
    """Ray task body: match and verify a chunk of pairs. `keypoints[i]` (N, >=2) original
    pixels, `descriptors[i]` (N, 128) uint8, `cameras[i]` the pycolmap.Camera of photo i;
    `required[k]`: the inliers pair k needs (default `min_num_inliers`)."""
    import pycolmap

    tvg_opts = pycolmap.TwoViewGeometryOptions()
    tvg_opts.min_num_inliers = options.min_num_inliers
    tvg_opts.ransac.max_error = options.ransac_max_error
    tvg_opts.ransac.max_num_trials = options.ransac_max_trials
    tvg_opts.ransac.random_seed = options.seed  # same input, same database
    unit: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in unit:
            if len(unit) > 64:  # pairs come sorted; old photos are not needed again soon
                unit.pop(next(iter(unit)))
            unit[i] = _unit(descriptors[i])
        return unit[i]

    out: list[PairResult] = []
    for k, (i, j) in enumerate(pairs):
        m = mutual_ratio_matches(get(i), get(j), options.max_ratio, options.max_distance)
        geom = None
        n_in = 0
        need = options.min_num_inliers
        if options.skip_hopeless and required is not None:
            need = max(need, required[k])
        if len(m) >= need:
            p1 = np.asarray(keypoints[i][:, :2], np.float64)
            p2 = np.asarray(keypoints[j][:, :2], np.float64)
            geom = pycolmap.estimate_two_view_geometry(cameras[i], p1, cameras[j], p2, m, tvg_opts)
            n_in = len(geom.inlier_matches)
            if n_in < options.min_num_inliers:
                n_in = 0
        out.append(PairResult(i, j, m, geom, n_in))
    return out


def _match_task(chunk: tuple[list[Pair], list[int]], **shared) -> list[PairResult]:
    pairs, required = chunk
    return match_chunk(pairs, required=required, **shared)


_match_task.__name__ = "match_chunk"  # the name report.json's tasks_by_node counts


def _gap(capture_gap: Callable[[int, int], int | None] | None, i: int, j: int) -> int | None:
    return capture_gap(i, j) if capture_gap else abs(i - j)


def match_pairs(
    pairs: Sequence[Pair],
    keypoints: Sequence[np.ndarray],
    descriptors: Sequence[np.ndarray],
    cameras: Sequence[object],
    options: MatchOptions,
    progress: Callable[[int], None] | None = None,
    capture_gap: Callable[[int, int], int | None] | None = None,
) -> list[PairResult]:
    """`capture_gap`: as in `write_to_database`, so a pair that cannot reach the inliers
    it needs is not verified."""
    pairs = sorted(pairs)
    n_chunks = parallel.num_chunks_for(len(pairs), min_chunk=40, per_cpu=4)
    chunks = [
        (chunk, [required_inliers(options, _gap(capture_gap, i, j)) for i, j in chunk])
        for chunk in parallel.chunked(pairs, n_chunks)
    ]
    # keypoints are cut to x, y: the scale and orientation are not needed for verification
    kps = [np.ascontiguousarray(k[:, :2]) for k in keypoints]
    return parallel.map_chunks(
        _match_task,
        chunks,
        weights=[len(c) for c, _ in chunks],
        shared={
            "keypoints": kps,
            "descriptors": list(descriptors),
            "cameras": list(cameras),
            "options": options,
        },
        progress=progress,
    )


def required_inliers(options: MatchOptions, capture_gap: int | None) -> int:
    """Inliers a pair needs to count as verified; `capture_gap` None: unknown (a new photo
    against a map photo), treated as far."""
    if capture_gap is not None and capture_gap <= options.near_gap:
        return options.min_num_inliers
    return max(options.min_num_inliers, options.min_num_inliers_far)


def write_to_database(
    database,
    image_ids: Sequence[int],
    results: Sequence[PairResult],
    options: MatchOptions | None = None,
    capture_gap: Callable[[int, int], int | None] | None = None,
) -> int:
    """Write raw matches and verified geometries, from the driver, in one transaction.
    A pair below `required_inliers` is stored as failed (its raw matches kept) and its
    `num_inliers` set to 0. Returns the number of verified pairs."""
    import pycolmap

    options = options or MatchOptions()
    verified = 0
    with pycolmap.DatabaseTransaction(database):
        for r in results:
            a, b = image_ids[r.i], image_ids[r.j]
            if database.exists_matches(a, b):
                continue
            if r.num_inliers < required_inliers(options, _gap(capture_gap, r.i, r.j)):
                r.num_inliers = 0
            database.write_matches(a, b, r.matches)
            if r.geometry is not None and r.num_inliers > 0:
                database.write_two_view_geometry(a, b, r.geometry)
                verified += 1
            else:
                database.write_two_view_geometry(a, b, pycolmap.TwoViewGeometry())
    return verified
