"""Matching guided by a tentative pose (pure functions).

A motion-blurred photo, or one from far off the mapped paths, keeps its keypoints but not
its descriptors: compared with every point of its candidates, few pass the ratio test,
because a blurred descriptor is nearly as close to the second-best point as to the best.
A tentative pose from those few cuts the competition down: each map point is projected
into the photo, and a keypoint is compared only with the points that land within
`radius_px` of it. The ratio test then runs among those neighbours, so a match needs
its descriptor to stand out only locally (as in the guided matching of two-view
geometry, and the "active search" of Sattler et al., 2012). The pose is then estimated
again from these matches and accepted on the usual terms (inlier count and ratio).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pipeline.localization.matching import Matches, MatchOptions, merge, to_unit


def project(
    points: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    img_from_cam,
    width: int,
    height: int,
    min_depth: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """(indices of `points` in front of the camera and inside the image, their pixels).
    `img_from_cam` maps (n, 3) camera-frame points to (n, 2) pixels (pycolmap's
    Camera.img_from_cam, or a plain pinhole in tests)."""
    cam = points @ R.T + t
    front = np.nonzero(cam[:, 2] > min_depth)[0]
    if len(front) == 0:
        return front, np.zeros((0, 2))
    uv = np.asarray(img_from_cam(np.ascontiguousarray(cam[front])), dtype=np.float64)
    inside = (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < width) & (uv[:, 1] < height)
    return front[inside], uv[inside]


def guided_matches(
    keypoints: np.ndarray,
    desc_u8: np.ndarray,
    point_ids: np.ndarray,
    point_uv: np.ndarray,
    point_desc_u8: np.ndarray,
    radius_px: float,
    opts: MatchOptions,
    neighbours: int = 16,
) -> Matches:
    """Each query keypoint against the map points projected within `radius_px` of it
    (`point_uv`, in the query's pixels; `point_desc_u8` their descriptors): the best one
    if its angle is under `opts.max_distance` and under `opts.max_ratio` times the
    second best's among those neighbours (the `neighbours` nearest; a lone one passes on
    the distance alone).
    One match per map point, the closest kept (`merge`)."""
    n = len(keypoints)
    if n == 0 or len(point_ids) == 0:
        return Matches.empty()
    k = min(neighbours, len(point_ids))
    _, nb = cKDTree(point_uv).query(keypoints, k=k, distance_upper_bound=radius_px)
    nb = nb.reshape(n, k)  # k == 1 gives (n,)
    valid = nb < len(point_ids)  # missing neighbours are reported as len(points)
    counts = valid.sum(axis=1)
    if counts.sum() == 0:
        return Matches.empty()
    qi = np.nonzero(valid)[0]
    pj = nb[valid]
    q = to_unit(desc_u8)
    d = point_desc_u8[pj].astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", q[qi], d), -1.0, 1.0))
    # Per keypoint: its closest neighbour and the next (pairs sorted by keypoint, angle).
    order = np.lexsort((ang, qi))
    qi, pj, ang = qi[order], pj[order], ang[order]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    first = starts[has]
    best = ang[first]
    second = np.full(len(first), np.pi)
    two = counts[has] > 1
    second[two] = ang[first[two] + 1]
    ok = (best < opts.max_distance) & (best < opts.max_ratio * second)
    sel = first[ok]
    m = Matches(
        qi[sel].astype(np.int64),
        point_ids[pj[sel]].astype(np.int64),
        ang[sel].astype(np.float32),
        {},
    )
    return merge([m])


@dataclass(frozen=True)
class GuidedOptions:
    """When and how a weak answer gets a guided second look (Localizer)."""

    enabled: bool = True
    # Search radius around each projected point, in pixels of the resized query (as
    # PoseOptions.ransac_max_error_px): the tentative pose rests on a few inliers and
    # may be a few pixels off at the image's edges.
    radius_px: float = 20.0
    # The tentative pose must rest on at least this many inliers, at least
    # PoseOptions.min_inlier_ratio of its correspondences: a first pass that failed on
    # its count alone, not one that matched noise.
    min_tentative_inliers: int = 8
    # Guided matching finds matches near any pose, right or wrong: the chance level is
    # measured on the query itself, by guided matching at decoy poses (the tentative
    # camera turned left and right by the angle that moves the image centre this many
    # search radii). The pose is accepted only with `chance_factor` times the inliers
    # of the better decoy (and PoseOptions' count and ratio). Chosen on tuning seeds
    # varied-3 and -10, with the tentative-pose test switched off to see the negatives:
    # photos of an unmapped room reached 0.8-2.9 times their chance level (2.9: a wall
    # of drawers, a pattern that repeats along the wall as the map's drawers do); the
    # blurred photos this pass exists for, 5.6-25 (4 is the geometric middle of the gap).
    decoy_shift_radii: float = 5.0
    chance_factor: float = 4.0
    # A guided pose is accepted only when well determined: its inliers leave the camera
    # centre a formal spread (largest standard deviation at `sigma_px` of image noise) of
    # at most `max_sigma_m`, and it stands within `max_moved_m` of the tentative pose.
    # On the small scene's blurred queries the formal spread was 0.001-0.05 m and the
    # real error up to 8 times that (0.25 m at 0.033); the guided pose moved up to 0.29 m
    # from the tentative one on right answers. One build of that map gave a 1.03 m wrong
    # answer (a novel view, whose right answers were 0.01-0.42 m off over six builds).
    sigma_px: float = 2.0
    max_sigma_m: float = 0.06
    max_moved_m: float = 0.4


def decoys(R: np.ndarray, t: np.ndarray, yaw_rad: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The camera (cam_from_world R, t) turned about its own vertical axis by -+`yaw_rad`,
    standing where it stands."""
    out = []
    for a in (-yaw_rad, yaw_rad):
        c, s = np.cos(a), np.sin(a)
        Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        out.append((Ry @ R, Ry @ t))
    return out
