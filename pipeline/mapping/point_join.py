"""Joining a fragment to the main model through the 3D points their photos' matches link.

Continuing the main model (merge.py) registers an outside photo only when one photo alone
sees 30 or more of the model's 3D points. A fragment can be linked well and still fail
that: in a varied room, the photographer turned from a bookcase's close-ups back into
the room, and the 11 close-ups (one model of their own) had 186 verified matches with the
photo before them, and 53 with a photo of the same shelf 60 photos later, yet no single
photo of the close-ups saw 30 points of the main model, and the map kept 149 of 160.

Here every verified pair between a photo of the main model and a photo of the fragment
adds its inlier matches whose two keypoints each have a 3D point in their own model: one
3D point in each frame, the same point in the world. A similarity fitted to those
correspondences by RANSAC moves the fragment onto the main model, which then holds both
(gcp_join.add_model). The mapper's next continuation retriangulates across the seam and
bundle-adjusts the whole, so the join's own accuracy only needs to be good enough for
that. A correspondence agrees with the fit when it lands within `tolerance` of its
distance from the main photo's camera (an angle, so no scale is assumed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.mapping.georef import Similarity, umeyama


@dataclass
class PointJoin:
    photos: int
    correspondences: int
    inliers: int
    pairs: int

    def to_json(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class PointJoinOptions:
    # correspondences agreeing with the fit: as many as a photo needs to register
    # (MapperOptions.abs_pose_min_num_inliers)
    min_inliers: int = 30
    # and at least this share of all correspondences
    min_inlier_ratio: float = 0.25
    # agreement: within this fraction of the point's distance from the main camera
    # (0.05 is about 3 degrees)
    tolerance: float = 0.05
    ransac_trials: int = 500
    seed: int = 0


def _points(rec, image_id: int) -> np.ndarray:
    """Per keypoint of the image, its 3D point id or -1."""
    im = rec.image(image_id)
    return np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D], dtype=np.int64)


def correspondences(database, main, other) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(points in `other`'s frame, the same points in `main`'s, their distance from the main
    camera that saw them, the verified pairs used), one row per pair of 3D points, from
    every verified pair between a photo registered in `main` and one registered in
    `other` only."""
    main_ids = {i for i in main.reg_image_ids()}
    other_ids = {i for i in other.reg_image_ids()} - main_ids
    pair_ids, counts = database.read_two_view_geometry_num_inliers()
    seen: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, float]] = {}
    cache: dict[tuple[int, int], np.ndarray] = {}
    pairs = 0
    for pid, n in zip(pair_ids, counts, strict=True):
        if n <= 0:
            continue
        i, j = divmod(int(pid), 2147483647)
        if i in main_ids and j in other_ids:
            a, b, swap = i, j, False
        elif j in main_ids and i in other_ids:
            a, b, swap = j, i, True
        else:
            continue
        matches = np.asarray(database.read_two_view_geometry(i, j).inlier_matches)
        if matches.size == 0:
            continue
        pairs += 1
        ka, kb = (matches[:, 1], matches[:, 0]) if swap else (matches[:, 0], matches[:, 1])
        pa = cache.setdefault((0, a), _points(main, a))[ka]
        pb = cache.setdefault((1, b), _points(other, b))[kb]
        centre = main.image(a).projection_center()
        for u, v in zip(pa, pb, strict=True):
            if u < 0 or v < 0 or (int(u), int(v)) in seen:
                continue
            xm = main.points3D[int(u)].xyz
            seen[(int(u), int(v))] = (other.points3D[int(v)].xyz, xm, np.linalg.norm(xm - centre))
    if not seen:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), pairs
    src, dst, depth = zip(*seen.values(), strict=True)
    return np.array(src), np.array(dst), np.array(depth), pairs


def fit(
    src: np.ndarray, dst: np.ndarray, depth: np.ndarray, options: PointJoinOptions
) -> tuple[Similarity | None, np.ndarray]:
    """The similarity dst ~ T(src) most correspondences agree with (RANSAC over triplets,
    refitted on its inliers twice), or None when too few agree."""
    n = len(src)
    none = np.zeros(n, bool)
    if n < max(3, options.min_inliers):
        return None, none
    tol = options.tolerance * np.maximum(depth, 1e-9)
    rng = np.random.default_rng(options.seed)
    best = none
    for _ in range(options.ransac_trials):
        sub = rng.choice(n, 3, replace=False)
        T = umeyama(src[sub], dst[sub])
        if not np.isfinite(T.scale) or T.scale <= 0:
            continue
        ok = np.linalg.norm(T.apply(src) - dst, axis=1) <= tol
        if ok.sum() > best.sum():
            best = ok
    if best.sum() < 3:
        return None, none
    for _ in range(2):
        T = umeyama(src[best], dst[best])
        best = np.linalg.norm(T.apply(src) - dst, axis=1) <= tol
        if best.sum() < 3:
            return None, none
    if best.sum() < options.min_inliers or best.sum() < options.min_inlier_ratio * n:
        return None, best
    return T, best


def join_by_points(
    database, models: list, options: PointJoinOptions | None = None
) -> tuple[list, list[PointJoin]]:
    """Models (largest first) with every other model that the matches place joined into
    the first; and what was joined. A joined model's photos and points are in the first
    model, in its frame, no track shared yet."""
    from pipeline.mapping.gcp_join import add_model

    options = options or PointJoinOptions()
    if len(models) < 2:
        return models, []
    main, rest, joined = models[0], [], []
    for m in models[1:]:
        src, dst, depth, pairs = correspondences(database, main, m)
        T, inliers = fit(src, dst, depth, options)
        if T is None:
            rest.append(m)
            continue
        m.transform(T.to_pycolmap())
        added = add_model(main, m)
        if added:
            joined.append(PointJoin(added, len(src), int(inliers.sum()), pairs))
    return [main, *rest], joined
