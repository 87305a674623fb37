"""Localisation parts on synthetic data: EXIF focal prior, decoding, pose with real pycolmap
(known focal, estimated focal, implausible focal), acceptance, matching merge, spot
combination. Fast: no map is built here (tests/test_localization_scene.py does that)."""

from __future__ import annotations

import io
import math

import numpy as np
import pycolmap
import pytest
from PIL import Image, TiffImagePlugin

from pipeline.geometry import look_pose, rotation_error_deg
from pipeline.localization.matching import Matches, MatchOptions, _match_block, merge
from pipeline.localization.multi import combine_at_spot
from pipeline.localization.pose import (
    PoseOptions,
    best_pose,
    camera_hypotheses,
    sanity_reason,
)
from pipeline.localization.query import (
    BadImage,
    FeatureExtractor,
    FocalPrior,
    decode,
    focal_plausible,
)


def jpeg(w=800, h=600, f35=None, seed=0) -> bytes:
    rng = np.random.default_rng(seed)
    # Blocks of random grey: plenty of corners for SIFT.
    small = rng.integers(0, 255, (max(h // 16, 1), max(w // 16, 1)), dtype=np.uint8)
    img = Image.fromarray(small).resize((w, h), Image.NEAREST)
    buf = io.BytesIO()
    if f35 is None:
        img.save(buf, "JPEG", quality=90)
    else:
        exif = Image.Exif()
        exif[0x010F] = "Maker"
        sub = exif.get_ifd(0x8769)
        sub[0xA405] = f35
        sub[0x920A] = TiffImagePlugin.IFDRational(4200, 1000)
        img.save(buf, "JPEG", quality=90, exif=exif.tobytes())
    return buf.getvalue()


def test_exif_focal_prior_in_pixels():
    grey, prior = decode(jpeg(f35=28))
    assert grey.shape == (600, 800)
    assert prior.source == "exif_35mm"
    # The EXIF/CIPA reading (pipeline.exif): 35 mm equivalent over the film's diagonal.
    assert prior.focal_px == pytest.approx(28 * math.hypot(800, 600) / math.hypot(36, 24))
    assert prior.make == "Maker"


def test_missing_or_implausible_exif_gives_no_prior():
    assert decode(jpeg())[1].focal_px is None
    # 2 mm "35 mm equivalent" would be a 170 degree lens: EXIF garbage, not a prior.
    _, prior = decode(jpeg(f35=2))
    assert prior.focal_px is None and prior.source == "none"
    assert not focal_plausible(50.0, 800, 600)
    assert focal_plausible(628.0, 800, 600)


@pytest.mark.parametrize(
    "data", [b"", b"\xff\xd8\xff\xe0 not a jpeg", b"GIF89a" + bytes(100), jpeg(w=48, h=48)]
)
def test_bad_images_are_rejected_clearly(data):
    with pytest.raises(BadImage):
        decode(data)


def test_sift_returns_keypoints_in_original_pixels():
    ext = FeatureExtractor(max_side=400)
    feats = ext(jpeg(w=800, h=600))
    assert len(feats.descriptors) > 100
    assert feats.descriptors.dtype == np.uint8 and feats.descriptors.shape[1] == 128
    assert feats.scale == pytest.approx(2.0)
    # Keypoints cover the original frame, not the 400 px one.
    assert feats.keypoints[:, 0].max() > 500 and feats.keypoints[:, 1].max() > 350
    assert set(feats.timings_ms) == {"decode", "resize", "sift"}


def _scene_points(f: float, n=300, outliers=0.3, seed=0):
    rng = np.random.default_rng(seed)
    pose = look_pose([2.0, 1.5, 1.0], heading=30.0, pitch=5.0)
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", f, 800, 600)
    pts_cam = np.column_stack(
        [rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(2, 8, n)]
    )
    pts_world = (pts_cam - pose.t) @ pose.R  # R^T (x - t), row-wise
    uv = np.array([cam.img_from_cam(p) for p in pts_cam])[:, :2]
    uv += rng.normal(0, 0.5, uv.shape)
    k = int(n * outliers)
    uv[:k] = rng.uniform([0, 0], [800, 600], (k, 2))
    return uv, pts_world, pose


def test_pose_with_exif_prior_recovers_true_pose():
    uv, xyz, truth = _scene_points(628.0)
    map_cams = [{"model": "SIMPLE_RADIAL", "width": 800, "height": 600,
                 "params": [628.0, 400.0, 300.0, 0.0]}]  # fmt: skip
    hyps = camera_hypotheses(FocalPrior(622.2, "exif_35mm"), 800, 600, map_cams)
    assert [h.source for h in hyps] == ["map"]  # within 5% of the map camera: same phone
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert why is None and res is not None
    assert np.linalg.norm(res.pose.center - truth.center) < 0.02
    assert rotation_error_deg(res.pose.R, truth.R) < 0.2
    assert res.inliers >= 200 and res.inlier_ratio > 0.6


def test_pose_without_exif_estimates_another_phones_focal_length():
    uv, xyz, truth = _scene_points(450.0)  # a wider lens than the mapping phone's
    map_cams = [{"model": "SIMPLE_RADIAL", "width": 800, "height": 600,
                 "params": [628.0, 400.0, 300.0, 0.0]}]  # fmt: skip
    hyps = camera_hypotheses(FocalPrior(None, "none"), 800, 600, map_cams)
    assert {h.source for h in hyps} == {"map", "estimated"}
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert res is not None and res.focal_source == "estimated"
    assert res.focal_px == pytest.approx(450.0, rel=0.02)
    assert np.linalg.norm(res.pose.center - truth.center) < 0.05


def _flat_wall_points(f: float, seed: int):
    """(uv, world points, pose): 300 points of a wall 4 m ahead, seen by a camera of focal
    length `f` (px) at 800 x 600 with 0.5 px noise."""
    rng = np.random.default_rng(seed)
    pose = look_pose([2.0, 1.5, 1.0], heading=30.0, pitch=0.0)
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", f, 800, 600)
    pts_cam = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(-1.5, 1.5, 300),
                               np.full(300, 4.0) + rng.normal(0, 0.01, 300)])  # fmt: skip
    xyz = (pts_cam - pose.t) @ pose.R
    uv = np.array([cam.img_from_cam(p) for p in pts_cam])[:, :2] + rng.normal(0, 0.5, (300, 2))
    return uv, xyz, pose


def test_flat_wall_without_exif_keeps_the_map_camera():
    """Facing a flat wall, focal length and distance trade off: a free focal length fits
    about as well anywhere along that valley, so the map's camera (the same phone) stands
    unless the estimate explains the points clearly better."""
    uv, xyz, pose = _flat_wall_points(628.0, seed=4)
    map_cams = [{"model": "SIMPLE_RADIAL", "width": 800, "height": 600,
                 "params": [628.0, 400.0, 300.0, 0.0]}]  # fmt: skip
    hyps = camera_hypotheses(FocalPrior(None, "none"), 800, 600, map_cams)
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert why is None and res.focal_source == "map"
    assert np.linalg.norm(res.pose.center - pose.center) < 0.05


def test_flat_wall_without_exif_or_map_camera_is_not_found():
    """With only a free focal length, a flat wall fixes the ratio of focal length to
    distance and not each: the pose is not well determined, and the answer says so rather
    than standing somewhere along that valley."""
    uv, xyz, _ = _flat_wall_points(450.0, seed=5)
    hyps = camera_hypotheses(FocalPrior(None, "none"), 800, 600, [])  # no map camera fits
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert res is None and why.startswith("pose not well determined"), why
    # The same camera before a room 2-8 m deep: the focal length is determined.
    uv, xyz, truth = _scene_points(450.0)
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert why is None and res.focal_px == pytest.approx(450.0, rel=0.02)
    assert np.linalg.norm(res.pose.center - truth.center) < 0.05


def test_exif_prior_of_another_phone_is_refined():
    uv, xyz, truth = _scene_points(450.0)
    map_cams = [{"model": "SIMPLE_RADIAL", "width": 800, "height": 600,
                 "params": [628.0, 400.0, 300.0, 0.0]}]  # fmt: skip
    # EXIF says 28 mm -> 467 px: 4% off the true 450, and not the mapping phone.
    hyps = camera_hypotheses(FocalPrior(467.0, "exif_35mm"), 800, 600, map_cams)
    assert [h.source for h in hyps] == ["exif", "exif_refined"]
    res, _ = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert res.focal_source == "exif_refined"
    assert res.focal_px == pytest.approx(450.0, rel=0.02)
    assert np.linalg.norm(res.pose.center - truth.center) < 0.05


def test_implausible_focal_estimate_is_rejected():
    uv, xyz, _ = _scene_points(120.0, outliers=0.0)  # a 146 degree field of view
    hyps = camera_hypotheses(FocalPrior(None, "none"), 800, 600, [])
    res, why = best_pose(uv, xyz, hyps, PoseOptions(), 1.0, 800, 600)
    assert res is None and why == "implausible focal length"


def test_sanity_rejects_poses_outside_the_map_or_at_odd_heights():
    bounds = {"points_lo": [0, 0, 0], "points_hi": [10, 3, 8],
              "centers_lo": [1, 1.4, 1], "centers_hi": [9, 1.7, 7]}  # fmt: skip
    opts = PoseOptions()
    assert sanity_reason(look_pose([5, 1.5, 4], 0), bounds, opts) is None
    assert "outside" in sanity_reason(look_pose([15, 1.5, 4], 0), bounds, opts)
    assert "height" in sanity_reason(look_pose([5, 4.0, 4], 0), bounds, opts)


def test_match_block_is_mutual_and_ratio_tested():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(50, 128)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    q = d[:20] + rng.normal(scale=0.02, size=(20, 128)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = np.vstack([q, q[:1]])  # a duplicate query: only one of the two can be mutual
    qi, mj, dist = _match_block(q, d, MatchOptions())
    assert set(mj.tolist()) == set(range(20))
    assert len(qi) == 20 and np.all(dist < 0.3)


def test_merge_keeps_one_correspondence_per_keypoint_and_point():
    a = Matches(np.array([0, 1, 2]), np.array([10, 11, 12]), np.array([0.1, 0.2, 0.3]), {0: 3})
    b = Matches(np.array([0, 3, 4]), np.array([20, 12, 13]), np.array([0.05, 0.1, 0.2]), {1: 3})
    m = merge([a, b])
    pairs = set(zip(m.query_idx.tolist(), m.point_idx.tolist(), strict=True))
    # kp 0 keeps its closer match (point 20); point 12 keeps kp 3 (0.1 < 0.3).
    assert pairs == {(0, 20), (1, 11), (3, 12), (4, 13)}
    assert m.per_image == {0: 3, 1: 3}


def _ans(pos, inliers=100, version="0001", heading=10.0):
    return {"found": True, "position": pos, "inliers": inliers, "heading_deg": heading,
            "cam_from_world": {"rotation": [1, 0, 0, 0], "translation": [0, 0, 0]},
            "map_version": version}  # fmt: skip


def test_spot_combination_rejects_the_outlier():
    answers = [
        _ans([1.0, 1.5, 2.0], 200, heading=0.0),
        _ans([1.1, 1.5, 2.0], 100, heading=90.0),
        _ans([6.0, 1.5, 2.0], 300),  # a confident but wrong photo, 5 m away
        {"found": False, "reason": "too little texture (3 features)"},
        _ans([1.05, 1.5, 2.1], 100),
    ]
    c = combine_at_spot(answers)
    assert c["found"] and c["photos_used"] == [0, 1, 4]
    assert [r["index"] for r in c["photos_rejected"]] == [2, 3]
    assert c["position"][0] == pytest.approx((1.0 * 200 + 1.1 * 100 + 1.05 * 100) / 400)
    assert c["heading_deg"] == 0.0  # the member with most inliers
    assert c["inliers"] == 400 and c["spread_m"] < 0.2


def test_spot_combination_is_honest_when_it_cannot_tell():
    assert not combine_at_spot([{"found": False, "reason": "x"}])["found"]
    two = combine_at_spot([_ans([0, 1.5, 0]), _ans([3, 1.5, 0])])
    assert not two["found"] and "disagree" in two["reason"]
