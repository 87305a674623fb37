"""Map building's pure steps, without a reconstruction: fast."""

from __future__ import annotations

import json

import numpy as np
import pytest

from contracts import mapstore
from contracts.storage import LocalStore, NotFound
from pipeline import mapbundle
from pipeline.geometry import look_pose
from pipeline.mapping.georef import (
    GCPError,
    read_gcp_csv,
    robust_similarity,
    umeyama,
)
from pipeline.mapping.matching import mutual_ratio_matches
from pipeline.mapping.pairs import PairMode, PairOptions, retrieval_pairs, select_pairs
from pipeline.mapping.retrieval import RetrievalIndex


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    R = _rot([1, 2, 3], 40)
    dst = 2.5 * src @ R.T + [1, -2, 3]
    T = umeyama(src, dst)
    assert T.scale == pytest.approx(2.5)
    assert np.allclose(T.R, R)
    assert np.allclose(T.apply(src), dst)


def test_robust_similarity_rejects_one_bad_control_point():
    rng = np.random.default_rng(1)
    src = rng.uniform(-3, 3, size=(6, 3))
    R = _rot([0, 1, 0], 75)
    dst = 0.8 * src @ R.T + [5, 0, 2] + rng.normal(scale=0.005, size=(6, 3))
    dst[2] += [1.0, 0.0, -0.5]  # one GCP measured on the wrong photo
    T, inliers = robust_similarity(src, dst, threshold=0.1)
    assert inliers.tolist() == [True, True, False, True, True, True]
    res = np.linalg.norm(T.apply(src) - dst, axis=1)
    assert np.max(res[inliers]) < 0.02
    assert T.scale == pytest.approx(0.8, rel=0.01)


def test_robust_similarity_rejects_a_gcp_a_compromise_would_keep():
    # Six GCPs, five in a 10 m room and one 12 m beyond it on a photo placed 18 cm off:
    # the fit on all six puts each within the 10 cm threshold (the most inliers, 6 cm at
    # worst), but the five others agree exactly.
    src = np.array([[0, 0, 0], [10, 0, 0], [10, 0, 8], [0, 0, 8], [22, 1, 4], [2, 0.5, 6.0]])
    dst = 1.3 * src @ _rot([0, 1, 0], 30).T + [1, 2, 3]
    dst[4] += [0.0, 0.0, 0.18]
    compromise = umeyama(src, dst)
    assert np.linalg.norm(compromise.apply(src) - dst, axis=1).max() < 0.1
    T, inliers = robust_similarity(src, dst, threshold=0.1)
    assert inliers.tolist() == [True, True, True, True, False, True]
    res = np.linalg.norm(T.apply(src) - dst, axis=1)
    assert res[inliers].max() < 1e-9 and res[4] == pytest.approx(0.18, abs=1e-9)


def test_gcp_csv_is_validated(tmp_path):
    ok = tmp_path / "ok.csv"
    ok.write_text("image,x,y,z\na.jpg,0,1.5,0\nb.jpg,1,1.5,0\nc.jpg,1,1.5,1\n")
    assert [g.name for g in read_gcp_csv(ok)] == ["a.jpg", "b.jpg", "c.jpg"]
    for body, msg in [
        ("name,x,y,z\na,0,0,0\n", "header"),
        ("image,x,y,z\na.jpg,0,zero,0\nb,0,0,0\nc,0,0,0\n", "numbers"),
        ("image,x,y,z\na.jpg,0,0,0\nb.jpg,1,0,0\n", "at least 3"),
    ]:
        p = tmp_path / "bad.csv"
        p.write_text(body)
        with pytest.raises(GCPError, match=msg):
            read_gcp_csv(p)
    with pytest.raises(GCPError, match="cannot read"):
        read_gcp_csv(tmp_path / "missing.csv")


def test_pairs_windowed_retrieval_and_exhaustive():
    n = 60
    sim = np.eye(n)
    sim[0, 55] = sim[55, 0] = 0.9  # the walk comes back to its start
    o = PairOptions(mode=PairMode.WINDOWED, window=3, exhaustive_below=10)
    windowed = select_pairs(n, o, None)
    assert (0, 3) in windowed and (0, 4) not in windowed
    assert len(windowed) == 3 * n - 6
    wr = select_pairs(n, PairOptions(window=3, retrieval_k=1, exhaustive_below=10), sim)
    assert (0, 55) in wr and set(windowed) < set(wr)
    # retrieval never repeats what the window already matches
    assert all(abs(i - j) > 3 for i, j in retrieval_pairs(sim, 2, exclude_within=3))
    assert len(select_pairs(8, o, None)) == 28  # small sets: exhaustive


def test_mutual_ratio_matching_finds_true_correspondences():
    rng = np.random.default_rng(2)
    d1 = rng.normal(size=(300, 128)).astype(np.float32)
    perm = rng.permutation(300)
    d2 = d1[perm] + rng.normal(scale=0.05, size=(300, 128)).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    m = mutual_ratio_matches(d1, d2, 0.8, 0.7)
    assert len(m) > 280
    assert np.all(perm[m[:, 1]] == m[:, 0])
    # random descriptors have no confident partner
    d3 = rng.normal(size=(300, 128)).astype(np.float32)
    d3 /= np.linalg.norm(d3, axis=1, keepdims=True)
    assert len(mutual_ratio_matches(d1, d3, 0.8, 0.7)) < 5


def test_retrieval_ranks_the_same_place_first(tmp_path):
    rng = np.random.default_rng(3)
    places = [rng.integers(0, 255, size=(400, 128)).astype(np.uint8) for _ in range(5)]
    idx = RetrievalIndex.learn(places)
    idx.add([f"p{k}" for k in range(5)], places)
    # a second view of place 3: most of its descriptors again, some new
    view = np.concatenate([places[3][:300], rng.integers(0, 255, (100, 128)).astype(np.uint8)])
    s = idx.scores(idx.describe(view)[None])[0]
    assert int(np.argmax(s)) == 3
    idx.save(tmp_path / "r.npz")
    back = RetrievalIndex.load(tmp_path / "r.npz")
    assert back.names == idx.names and np.allclose(back.vectors, idx.vectors)


def test_retrieval_words_are_as_good_as_scipys_kmeans():
    """The vocabulary's k-means (BLAS distances): separated blobs give one word each; on
    SIFT-like data its within-cluster error is no worse than scipy's kmeans2 (the
    implementation before) from the same k-means++ seeding rule; the same seed, the same
    words."""
    from scipy.cluster.vq import kmeans2

    from pipeline.mapping.retrieval import _as_float, kmeans

    rng = np.random.default_rng(7)
    centres = rng.normal(size=(8, 16)).astype(np.float32) * 10
    blobs = np.concatenate([c + rng.normal(scale=0.1, size=(200, 16)) for c in centres])
    words = kmeans(blobs.astype(np.float32), 8, 15, np.random.default_rng(0))
    nearest = np.linalg.norm(centres[:, None] - words[None], axis=2).min(axis=1)
    assert nearest.max() < 0.1

    data = _as_float(rng.integers(0, 120, (6000, 128)).astype(np.uint8))

    def error(c):
        d2 = (data * data).sum(1)[:, None] - 2 * data @ c.T + (c * c).sum(1)[None]
        return float(np.maximum(d2, 0).min(axis=1).sum())

    ours = kmeans(data, 32, 15, np.random.default_rng(1))
    theirs, _ = kmeans2(data, 32, iter=15, minit="++", seed=1)
    assert error(ours) <= 1.01 * error(theirs)
    assert np.array_equal(ours, kmeans(data, 32, 15, np.random.default_rng(1)))


def test_up_floor_alignment_of_a_tilted_model():
    """Cameras of a walk at 1.5 m in a frame rotated and scaled at random: the alignment
    brings +Y up, the floor to 0 and the camera height to the assumed 1.5 m."""
    import pycolmap

    from pipeline.mapping.georef import GeorefOptions, up_floor_transform

    R0 = _rot([1, 0.3, -0.2], 50)
    s0, t0 = 0.37, np.array([3.0, -1.0, 2.0])
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_id(
        1, pycolmap.CameraModelId.SIMPLE_PINHOLE, 500, 640, 480
    )
    rec.add_camera_with_trivial_rig(cam)
    rng = np.random.default_rng(4)
    for k in range(20):
        pose = look_pose([k * 0.3, 1.5, 2.0], heading=k * 17.0, pitch=rng.normal(0, 5))
        # the same pose in the distorted frame x' = s0 R0 x + t0
        R = pose.R @ R0.T
        c = s0 * R0 @ pose.center + t0
        im = pycolmap.Image(name=f"{k}.jpg", camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    for p in rng.uniform([0, 0, 0], [6, 3, 6], size=(300, 3)):
        p[1] = 0.0 if rng.random() < 0.3 else p[1]  # some floor points
        rec.add_point3D(s0 * R0 @ p + t0, pycolmap.Track())
    T = up_floor_transform(rec, GeorefOptions())
    up = T.R @ (R0 @ np.array([0.0, 1.0, 0.0]))
    assert np.degrees(np.arccos(np.clip(up[1], -1, 1))) < 3.0
    heights = [T.apply(s0 * R0 @ np.array([k * 0.3, 1.5, 2.0]) + t0)[1] for k in range(20)]
    assert np.median(heights) == pytest.approx(1.5, abs=0.05)


def _fake_bundle(d, tag: str):
    """A bundle-shaped directory (real files, tiny content) for the store round trip."""
    (d / "model").mkdir(parents=True)
    (d / "model" / "images.bin").write_bytes(b"model-" + tag.encode())
    (d / "database.db").write_bytes(b"db")
    (d / "stats.json").write_text(json.dumps({"photos_given": 1, "metric": True}))
    (d / "manifest.json").write_text(json.dumps({"schema": mapbundle.SCHEMA, "files": []}))
    return d


def test_publish_is_atomic_and_versions_increase(tmp_path):
    store = LocalStore(tmp_path / "store")
    assert mapstore.current(store, "lib") is None
    with pytest.raises(NotFound):
        mapstore.fetch(store, "lib", None, tmp_path / "x")
    v1 = mapstore.publish(store, "lib", _fake_bundle(tmp_path / "b1", "one"))
    # an upload that died before its manifest: not a version, and its number is skipped
    store.put_bytes("maps/lib/versions/0002/model/images.bin", b"partial")
    v3 = mapstore.publish(store, "lib", _fake_bundle(tmp_path / "b3", "three"))
    assert (v1, v3) == ("0001", "0003")
    assert mapstore.versions(store, "lib") == ["0001", "0003"]
    assert mapstore.current(store, "lib") == "0003"
    got = mapstore.fetch(store, "lib", None, tmp_path / "got")
    assert (got / "model" / "images.bin").read_bytes() == b"model-three"
    b = mapbundle.load(got)
    assert b.manifest["version"] == "0003" and b.metric
    old = mapstore.fetch(store, "lib", "0001", tmp_path / "got")  # replaces
    assert (old / "model" / "images.bin").read_bytes() == b"model-one"
    with pytest.raises(mapbundle.BundleError):
        mapbundle.load(tmp_path / "b1" / "model")


def test_implausible_exif_focal_length_is_no_prior():
    from pipeline.mapping.database import focal_prior
    from pipeline.mapping.features import ExifCamera

    # 28 mm equivalent on a 4:3 photo: COLMAP's reading, a real prior.
    f, prior = focal_prior(ExifCamera(800, 600, focal_length_35mm=28))
    assert prior and f == pytest.approx(28 * 1000 / np.hypot(36, 24))
    # Garbage EXIF (65535 mm, 0, 1 mm) falls back to the guess, flagged as no prior.
    for bad in (65535, 0, 1.0):
        f, prior = focal_prior(ExifCamera(800, 600, focal_length_35mm=bad))
        assert not prior and f == pytest.approx(1.2 * 800)


def test_merge_renames_the_second_maps_names_the_first_uses():
    from pipeline.mapping.merge_maps import merged_names

    assert merged_names(["a.jpg", "b.jpg"], ["c.jpg"], "b-") == {}
    assert merged_names(["a.jpg", "b.jpg"], ["b.jpg", "c.jpg"], "b-") == {"b.jpg": "b-b.jpg"}
    # the new name is free in both maps
    got = merged_names(["x.jpg", "b-x.jpg"], ["x.jpg", "b-2-x.jpg"], "b-")
    assert got == {"x.jpg": "b-3-x.jpg"}


def _two_views(n_shared: int, n_other: int, seed: int):
    """Keypoints and descriptors of two photos of one random scene: `n_shared` points seen
    by both (the same descriptor, a little noise), `n_other` seen by one photo only."""
    import pycolmap

    rng = np.random.default_rng(seed)
    cam = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", 500.0, 640, 480)
    X = rng.uniform([-2, -1.5, 4], [2, 1.5, 7], size=(n_shared, 3))
    centres = (np.zeros(3), np.array([0.6, 0.0, 0.0]))
    kps, descs = [], []
    base = rng.normal(size=(n_shared, 128))
    for c in centres:
        x = X - c
        uv = 500.0 * x[:, :2] / x[:, 2:] + [320, 240]
        uv += rng.normal(scale=0.3, size=uv.shape)
        d = base + rng.normal(scale=0.05, size=base.shape)
        own_uv = rng.uniform([0, 0], [640, 480], size=(n_other, 2))
        own_d = rng.normal(size=(n_other, 128))
        kps.append(np.vstack([uv, own_uv]))
        d = np.vstack([d, own_d])
        descs.append(np.clip(64 + 20 * d, 0, 255).astype(np.uint8))
    return kps, descs, [cam, cam]


def test_a_pair_that_cannot_reach_its_inliers_is_not_verified_and_gets_the_same_verdict():
    """Verification is skipped only where it could not succeed: with fewer raw matches
    than the inliers a pair needs, the stored verdict is 'failed' whether or not RANSAC
    ran, and a pair with enough matches is verified as before."""
    from pipeline.mapping.matching import MatchOptions, match_chunk

    kps, descs, cams = _two_views(n_shared=35, n_other=300, seed=4)
    pairs = [(0, 1)]
    fast = MatchOptions()
    slow = MatchOptions(skip_hopeless=False)
    for need in (15, 50):
        a = match_chunk(pairs, kps, descs, cams, fast, required=[need])[0]
        b = match_chunk(pairs, kps, descs, cams, slow, required=[need])[0]
        assert 30 <= len(a.matches) < 50 and np.array_equal(a.matches, b.matches)
        assert b.geometry is not None and b.num_inliers >= 30  # RANSAC finds the 35
        if need == 15:  # enough matches: verified, exactly as without the shortcut
            assert a.num_inliers == b.num_inliers
        else:  # too few to reach 50: not verified, and stored as failed either way
            assert a.geometry is None and a.num_inliers == 0
            assert b.num_inliers < need


def test_mapper_options_reach_colmap():
    """MapperOptions' bundle-adjustment fields are what COLMAP's incremental pipeline gets:
    by default the lighter global BA, and COLMAP's own settings when asked for."""
    from pipeline.mapping.mapper import MapperOptions, _incremental_options

    light = _incremental_options(MapperOptions())
    assert light.ba_global_frames_ratio == pytest.approx(1.3)
    assert light.ba_global_points_ratio == pytest.approx(1.3)
    assert light.mapper.ba_global_ignore_redundant_points3D is True
    colmap = _incremental_options(
        MapperOptions(ba_global_ratio=1.1, ba_global_ignore_redundant_points=False)
    )
    assert colmap.ba_global_frames_ratio == pytest.approx(1.1)
    assert colmap.mapper.ba_global_ignore_redundant_points3D is False
    assert light.ba_global_max_refinements == 5  # COLMAP's default
    assert (
        _incremental_options(MapperOptions(ba_global_max_refinements=2)).ba_global_max_refinements
        == 2
    )
