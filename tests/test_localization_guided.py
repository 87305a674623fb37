"""Matching guided by a tentative pose (pipeline.localization.guided)."""

from __future__ import annotations

import numpy as np

from pipeline.localization.guided import guided_matches, project
from pipeline.localization.matching import MatchOptions, match_points

F, W, H = 500.0, 640, 480


def _pinhole(cam: np.ndarray) -> np.ndarray:
    return np.c_[F * cam[:, 0] / cam[:, 2] + W / 2, F * cam[:, 1] / cam[:, 2] + H / 2]


def _u8(v: np.ndarray) -> np.ndarray:
    v = np.abs(v)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.clip(np.round(v * 512), 0, 255).astype(np.uint8)


class _Index:
    """What match_points reads of a MapIndex."""

    def __init__(self, point_desc):
        self.point_desc = point_desc


def _repetitive_wall(rng, n_kinds=10, per_kind=30):
    """A wall 4 m in front of the camera, covered with `n_kinds` patterns repeated
    `per_kind` times (shelves of the same books): every descriptor has near twins."""
    kinds = rng.random((n_kinds, 128))
    desc = np.repeat(kinds, per_kind, axis=0) + 0.02 * rng.random((n_kinds * per_kind, 128))
    n = len(desc)
    xyz = np.c_[rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), np.full(n, 4.0)]
    return xyz, _u8(desc)


def test_projection_keeps_points_in_front_and_inside_the_image():
    pts = np.array([[0, 0, 2.0], [0, 0, -2.0], [10, 0, 1.0], [0.1, 0.1, 3.0]])
    ids, uv = project(pts, np.eye(3), np.zeros(3), _pinhole, W, H)
    assert ids.tolist() == [0, 3]
    np.testing.assert_allclose(uv[0], [W / 2, H / 2])


def test_guided_matching_separates_twins_that_the_ratio_test_cannot():
    rng = np.random.default_rng(0)
    xyz, pdesc = _repetitive_wall(rng)
    seen = rng.choice(len(xyz), 120, replace=False)
    uv_true = _pinhole(xyz[seen])
    kps = uv_true + rng.normal(0, 1.0, uv_true.shape)
    qdesc = _u8(pdesc[seen].astype(float) + 8.0 * rng.random((len(seen), 128)))
    opts = MatchOptions()
    plain = match_points(_Index(pdesc), qdesc, opts)
    # A tentative pose 2 cm and half a degree off: projections a few pixels off.
    a = np.radians(0.5)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    ids, uv = project(xyz, R, np.array([0.02, 0, 0]), _pinhole, W, H)
    g = guided_matches(kps, qdesc, ids, uv, pdesc[ids], 12.0, opts)
    right_g = int(np.sum(g.point_idx == seen[g.query_idx]))
    right_p = int(np.sum(plain.point_idx == seen[plain.query_idx]))
    assert right_p < 40  # twins everywhere: the global ratio test rejects most
    assert right_g >= 90 and right_g >= 0.95 * len(g.query_idx)
    # one match per map point and per keypoint
    assert len(set(g.point_idx.tolist())) == len(g.point_idx)
    assert len(set(g.query_idx.tolist())) == len(g.query_idx)


def test_guided_matching_finds_nothing_where_nothing_projects():
    rng = np.random.default_rng(1)
    xyz, pdesc = _repetitive_wall(rng)
    ids, uv = project(xyz, np.eye(3), np.zeros(3), _pinhole, W, H)
    far = np.c_[rng.uniform(0, W, 50), rng.uniform(0, H, 50)] + 5000.0
    g = guided_matches(far, pdesc[:50], ids, uv, pdesc[ids], 12.0, MatchOptions())
    assert len(g.query_idx) == 0
