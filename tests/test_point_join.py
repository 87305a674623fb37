"""A fragment joined to the main model through the 3D points their photos' verified
matches link (pipeline/mapping/point_join.py), on synthetic reconstructions: one room's
8 cameras looking at 80 points, split in two models that each hold their own copy of
some of the points in a frame of their own, and a real COLMAP database holding the
verified pairs between them (keypoints numbered differently in every photo, so a pair
read the wrong way round would link the wrong points)."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from synthetic_models import frame, look_at

from pipeline.mapping.build import _with_fragments
from pipeline.mapping.georef import Similarity, camera_centres
from pipeline.mapping.point_join import PointJoinOptions, correspondences, join_by_points

N_POINTS = 80
CAMERA = (500.0, 800, 600)  # focal, width, height


def _world():
    rng = np.random.default_rng(7)
    pts = rng.uniform([2, 0.0, 2], [6, 2.5, 6], size=(N_POINTS, 3))
    cams = []
    for i in range(8):
        a = 2 * np.pi * i / 8
        c = np.array([4 + 3.5 * np.cos(a), 1.5, 4 + 3.5 * np.sin(a)])
        cams.append((f"{i:04d}.jpg", i + 1, c, look_at(c, np.array([4, 1.2, 4]))))
    # keypoint k of photo i is point perm[i][k]
    perms = [rng.permutation(N_POINTS) for _ in cams]
    return pts, cams, perms


def _model(world, photos: list[int], points: range, into: Similarity):
    """The photos `photos` (indices) registered, holding `points`, moved into `into`."""
    pts, cams, perms = world
    f, w, h = CAMERA
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_PINHOLE, f, w, h)
    )
    for k, (name, iid, _, pose) in enumerate(cams):
        P = pts[perms[k]]
        pc = (pose.matrix()[:, :3] @ P.T).T + pose.matrix()[:, 3]
        xy = f * pc[:, :2] / pc[:, 2:] + [w / 2, h / 2]
        image = pycolmap.Image(name=name, keypoints=xy, camera_id=1, image_id=iid)
        if k in photos:
            rec.add_image_with_trivial_frame(image, pose)
    for j in points:
        track = pycolmap.Track()
        for k in photos:
            track.add_element(cams[k][1], int(np.flatnonzero(perms[k] == j)[0]))
        rec.add_point3D(pts[j], track, np.array([128, 128, 128], np.uint8))
    rec.transform(into.to_pycolmap())
    return rec


def _database(path, world, pairs: list[tuple[int, int]], wrong: int = 0):
    """A COLMAP database with the photos and, for each pair, every point as an inlier
    match; `wrong`: that many matches of each pair linking the wrong keypoints."""
    pts, cams, perms = world
    db = pycolmap.Database.open(str(path))
    f, w, h = CAMERA
    db.write_camera(
        pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_PINHOLE, f, w, h),
        use_camera_id=True,
    )
    for name, iid, _, _ in cams:
        db.write_image(pycolmap.Image(name=name, camera_id=1, image_id=iid), use_image_id=True)
    rng = np.random.default_rng(1)
    for a, b in pairs:
        inv_a, inv_b = np.argsort(perms[a]), np.argsort(perms[b])
        m = np.stack([inv_a, inv_b], axis=1)  # (keypoint in a, keypoint in b) per point
        if wrong:
            m[:wrong, 1] = rng.permutation(m[:wrong, 1])
        tvg = pycolmap.TwoViewGeometry()
        tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        tvg.inlier_matches = m.astype(np.uint32)
        i, j = cams[a][1], cams[b][1]
        if i > j:
            tvg.inlier_matches = m[:, ::-1].copy().astype(np.uint32)
            i, j = j, i
        db.write_two_view_geometry(i, j, tvg)
    return db


@pytest.mark.parametrize("main_first", [True, False])
def test_a_fragment_the_matches_link_is_joined_where_it_belongs(tmp_path, main_first):
    world = _world()
    truth = {name: c for name, _, c, _ in world[1]}
    # the main model's photos have the lower image ids, or the higher (pairs read swapped)
    mine, theirs = ([0, 1, 2, 3, 4], [5, 6, 7]) if main_first else ([3, 4, 5, 6, 7], [0, 1, 2])
    main = _model(world, mine, range(0, 55), Similarity(1.0, np.eye(3), np.zeros(3)))
    frag = _model(world, theirs, range(15, 80), frame(2.3, 1.2, [5, -1, 7]))
    db = _database(tmp_path / "d.db", world, [(mine[-1], theirs[0]), (mine[0], theirs[-1])], 8)
    src, dst, depth, pairs = correspondences(db, main, frag)
    assert pairs == 2 and len(src) >= 40  # points 15..54, seen from both pairs, and 8 wrong
    models, joined = join_by_points(db, [main, frag])
    assert len(models) == 1 and len(joined) == 1
    assert joined[0].photos == 3 and joined[0].inliers == 40
    rec = models[0]
    assert rec.num_reg_images() == 8 and rec.num_points3D() == 55 + 65
    c = camera_centres(rec)
    assert max(np.linalg.norm(c[n] - truth[n]) for n in truth) < 1e-6
    assert rec.compute_mean_reprojection_error() < 1e-6


def test_a_fragment_with_too_few_shared_points_or_a_false_link_stays_out(tmp_path):
    world = _world()
    main = _model(world, [0, 1, 2, 3, 4], range(0, 30), Similarity(1.0, np.eye(3), np.zeros(3)))
    # 10 points in both models: fewer than a photo needs to register
    frag = _model(world, [5, 6, 7], range(20, 80), frame(0.5, -0.4, [1, 2, 3]))
    db = _database(tmp_path / "a.db", world, [(4, 5), (0, 7)])
    models, joined = join_by_points(db, [main, frag])
    assert joined == [] and len(models) == 2 and models[0].num_reg_images() == 5
    # Plenty of shared points, but the matches link them at random (a false pair).
    main = _model(world, [0, 1, 2, 3, 4], range(0, 80), Similarity(1.0, np.eye(3), np.zeros(3)))
    frag = _model(world, [5, 6, 7], range(0, 80), frame(0.5, -0.4, [1, 2, 3]))
    db = _database(tmp_path / "b.db", world, [(4, 5)], wrong=N_POINTS)
    models, joined = join_by_points(db, [main, frag], PointJoinOptions())
    assert joined == [] and len(models) == 2


def test_a_fragment_the_continued_mapper_did_not_take_in_stays_listed():
    world = _world()
    eye = Similarity(1.0, np.eye(3), np.zeros(3))
    main = _model(world, [0, 1, 2, 3], range(80), eye)
    frag = _model(world, [5, 6, 7], range(80), eye)
    grown = _model(world, [0, 1, 2, 3, 4], range(80), eye)  # took photo 4, not the fragment
    assert [m.num_reg_images() for m in _with_fragments([grown], [frag])] == [5, 3]
    # a fragment the continuation absorbed, or rebuilt as a model of its own, goes
    absorbed = _model(world, [0, 1, 2, 3, 5, 6, 7], range(80), eye)
    assert [m.num_reg_images() for m in _with_fragments([absorbed], [frag])] == [7]
    rebuilt = _model(world, [5, 6, 7], range(80), eye)
    assert [m.num_reg_images() for m in _with_fragments([main, rebuilt], [frag])] == [4, 3]
