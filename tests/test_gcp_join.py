"""Models no photo links, joined through their GCPs (pipeline/mapping/gcp_join.py), on
synthetic reconstructions: two rooms of cameras looking at their own points, each model
in a frame of its own (scale, rotation, offset), as the mapper returns fragments."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from synthetic_models import frame, look_at

from pipeline.mapping.gcp_join import join_by_gcps
from pipeline.mapping.georef import GCP, GeorefOptions, Similarity, camera_centres, georeference

ROOMS = {"a": 0.0, "b": 10.0}  # x offset of each room's 6 cameras


def _world():
    """The true poses: per room 6 cameras on a ring around 40 points."""
    rng = np.random.default_rng(3)
    rooms = {}
    for k, (room, x0) in enumerate(ROOMS.items()):
        pts = rng.uniform([x0 + 2, 0.0, 2], [x0 + 6, 2.5, 6], size=(40, 3))
        cams = []
        for i in range(6):
            a = 2 * np.pi * i / 6
            c = np.array([x0 + 4 + 3.5 * np.cos(a), 1.5, 4 + 3.5 * np.sin(a)])
            cams.append(
                (f"{room}{i}.jpg", 1 + 6 * k + i, c, look_at(c, np.array([x0 + 4, 1.2, 4])))
            )
        rooms[room] = (pts, cams)
    return rooms


def _model(rooms: dict, which: list[str], into: Similarity, all_frames: bool, also=(), only=None):
    """One model holding `which` rooms, moved into its own frame `into`. `all_frames`: every
    photo's frame is in it, the others unregistered (as a model in memory after mapping).
    `also`: photos of other rooms registered too (models the mapper returns may overlap)."""
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 500.0, 800, 600
    )
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    for room, (pts, cams) in rooms.items():
        for name, iid, _, pose in cams:
            if room not in which and not all_frames and name not in also:
                continue
            # 40 keypoints: each photo sees every point of its room (projected, exact).
            pc = (pose.matrix()[:, :3] @ pts.T).T + pose.matrix()[:, 3]
            xy = 500.0 * pc[:, :2] / pc[:, 2:] + [400.0, 300.0]
            image = pycolmap.Image(name=name, keypoints=xy, camera_id=1, image_id=iid)
            if (room in which and (only is None or name in only)) or name in also:
                rec.add_image_with_trivial_frame(image, pose)
            else:
                rec.add_image_with_trivial_frame(image)
    for room in which:
        pts, cams = rooms[room]
        for j, xyz in enumerate(pts):
            track = pycolmap.Track()
            for name, iid, _, _ in cams:
                if only is None or name in only:
                    track.add_element(iid, j)
            rec.add_point3D(xyz, track, np.array([128, 128, 128], np.uint8))
    rec.transform(into.to_pycolmap())
    return rec


@pytest.mark.parametrize("all_frames", [False, True])
def test_a_model_no_photo_links_is_joined_where_its_gcps_put_it(all_frames):
    rooms = _world()
    truth = {n: c for _, cams in rooms.values() for n, _, c, _ in cams}
    a = _model(rooms, ["a"], frame(0.7, 0.4, [1, 2, 3]), all_frames)
    b = _model(rooms, ["b"], frame(1.9, -1.1, [-5, 0, 8]), all_frames)
    gcps = [
        GCP(n, tuple(truth[n]))
        for n in ("a0.jpg", "a2.jpg", "a4.jpg", "b1.jpg", "b3.jpg", "b5.jpg")
    ]
    models, joined = join_by_gcps([a, b], gcps, threshold_m=0.1)
    assert len(models) == 1 and len(joined) == 1
    assert joined[0].photos == 6 and joined[0].gcps == ["b1.jpg", "b3.jpg", "b5.jpg"]
    rec = models[0]
    assert rec.num_reg_images() == 12 and rec.num_points3D() == 80
    # In the first model's frame: its GCP fit puts every camera where it was taken.
    T = georeference(rec, gcps, GeorefOptions())
    assert T.gcp_rejected == [] and max(T.gcp_residuals_m.values()) < 1e-6
    c = camera_centres(rec)
    assert max(np.linalg.norm(c[n] - truth[n]) for n in truth) < 1e-6
    # Its points came along and still project where their photos saw them.
    assert rec.compute_mean_reprojection_error() < 1e-6


def test_a_model_whose_gcps_disagree_stays_out():
    rooms = _world()
    truth = {n: c for _, cams in rooms.values() for n, _, c, _ in cams}
    a = _model(rooms, ["a"], frame(1.0, 0.0, [0, 0, 0]), False)
    b = _model(rooms, ["b"], frame(1.0, 0.5, [2, 0, 0]), False)
    wrong = dict(truth, **{"b3.jpg": truth["b3.jpg"] + [0.0, 0.0, 1.5]})  # one GCP 1.5 m off
    gcps = [
        GCP(n, tuple(wrong[n]))
        for n in ("a0.jpg", "a2.jpg", "a4.jpg", "b1.jpg", "b3.jpg", "b5.jpg")
    ]
    models, joined = join_by_gcps([a, b], gcps, threshold_m=0.1)
    assert joined == [] and len(models) == 2 and models[0].num_reg_images() == 6
    # Too few GCPs in the other model: left out as well.
    models, joined = join_by_gcps([a, b], gcps[:5], threshold_m=0.1)
    assert joined == [] and len(models) == 2


def test_a_photo_in_both_models_keeps_the_main_models_pose():
    rooms = _world()
    truth = {n: c for _, cams in rooms.values() for n, _, c, _ in cams}
    a = _model(rooms, ["a"], frame(1.0, 0.0, [0, 0, 0]), False)
    b = _model(rooms, ["b"], frame(0.5, 2.0, [3, 1, -2]), False, also=["a5.jpg"])
    gcps = [
        GCP(n, tuple(truth[n]))
        for n in ("a0.jpg", "a2.jpg", "a4.jpg", "b1.jpg", "b3.jpg", "b5.jpg")
    ]
    models, joined = join_by_gcps([a, b], gcps, threshold_m=0.1)
    assert len(models) == 1 and joined[0].photos == 6  # b's six; a5 was the main model's
    rec = models[0]
    assert rec.num_reg_images() == 12 and rec.num_points3D() == 80
    c = camera_centres(rec)
    assert max(np.linalg.norm(c[n] - truth[n]) for n in truth) < 1e-6


def test_one_room_split_in_two_overlapping_models_joins_through_their_shared_photos():
    # Neither half holds 3 GCPs; together they do, and they share three photos.
    rooms = _world()
    truth = {n: c for _, cams in rooms.values() for n, _, c, _ in cams}
    a = _model(rooms, ["a"], frame(1.0, 0.0, [0, 0, 0]), False)
    b1 = _model(
        rooms,
        ["b"],
        frame(0.5, 2.0, [3, 1, -2]),
        False,
        only={"b0.jpg", "b1.jpg", "b2.jpg", "b3.jpg"},
    )
    b2 = _model(
        rooms,
        ["b"],
        frame(1.5, -0.7, [0, 2, 9]),
        False,
        only={"b1.jpg", "b2.jpg", "b3.jpg", "b4.jpg", "b5.jpg"},
    )
    gcps = [
        GCP(n, tuple(truth[n]))
        for n in ("a0.jpg", "a2.jpg", "a4.jpg", "b0.jpg", "b4.jpg", "b5.jpg")
    ]
    models, joined = join_by_gcps([a, b2, b1], gcps, threshold_m=0.1)
    assert len(models) == 1 and joined[0].photos == 6
    c = camera_centres(models[0])
    assert models[0].num_reg_images() == 12
    assert max(np.linalg.norm(c[n] - truth[n]) for n in truth) < 1e-6


def test_gcps_that_do_not_agree_with_the_model_leave_it_not_metric():
    # Four GCPs measured at random places, none where its photo was taken: the GCPs' best
    # frame is applied, but the map is not called metric, and the warning says why.
    rooms = _world()
    a = _model(rooms, ["a"], frame(1.0, 0.0, [0, 0, 0]), False)
    rng = np.random.default_rng(5)
    gcps = [GCP(n, tuple(rng.uniform(-5, 5, 3))) for n in ("a0.jpg", "a1.jpg", "a3.jpg", "a4.jpg")]
    g = georeference(a, gcps, GeorefOptions())
    assert g.method == "gcp" and g.metric is False
    assert any("no 3 control points agree" in w and "not called metric" in w for w in g.warnings)
    # The same photos with their true centres: metric.
    truth = {n: c for _, cams in rooms.values() for n, _, c, _ in cams}
    b = _model(rooms, ["a"], frame(1.0, 0.0, [0, 0, 0]), False)
    g = georeference(b, [GCP(x.name, tuple(truth[x.name])) for x in gcps], GeorefOptions())
    assert g.metric is True and g.gcp_rejected == []
