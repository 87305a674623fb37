"""The rendered scene: real-looking photos whose ground truth is exact (docs/scene.md)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import LineString, shape

from pipeline import exif
from pipeline.geometry import Pose
from pipeline.scene import generate as gen
from pipeline.scene import layout as lay
from pipeline.scene.render import Renderer
from pipeline.scene.trajectory import mapping_walk
from pipeline.shortest_path import free_space, path_length


def _load(scene: Path, name: str):
    return json.loads((scene / "ground_truth" / name).read_text())


def test_layout_and_counts(small_scene):
    meta = _load(small_scene, "scene.json")
    assert meta["schema"] == "indoornav-scene/1" and meta["size"] == "small"
    images = sorted(p.name for p in (small_scene / "images").iterdir())
    assert 30 <= len(images) <= 60
    assert images == [im["name"] for im in _load(small_scene, "images.json")]
    queries = _load(small_scene, "queries.json")
    variants = {q["variant"] for q in queries}
    assert variants == {"mapping", "novel", "lighting", "blur", "moved", "outside", "blank"}
    assert all(q["positive"] == (q["variant"] not in ("outside", "blank")) for q in queries)
    assert all((small_scene / "queries" / q["name"]).is_file() for q in queries)
    assert (small_scene / "contact_sheet.png").stat().st_size > 10_000


def test_photos_carry_exif_focal_and_camera(small_scene):
    meta = _load(small_scene, "scene.json")
    im = Image.open(small_scene / "images" / "0000.jpg")
    assert im.size == (meta["camera"]["width"], meta["camera"]["height"])
    tags = im.getexif()
    sub = tags.get_ifd(0x8769)
    assert tags[0x010F] == meta["camera"]["make"] and tags[0x0110] == meta["camera"]["model_name"]
    assert float(sub[0x920A]) == pytest.approx(meta["camera"]["focal_length_mm"], abs=1e-3)
    f35 = sub[0xA405]
    # The EXIF/CIPA reading of the 35 mm equivalent (COLMAP's too) gives the true focal
    # length in pixels, to the tag's whole millimetre.
    got = exif.focal_px_from_35mm(f35, *im.size)
    assert got == pytest.approx(meta["camera"]["params"][0], rel=0.01)


def test_photographer_protocol(small_scene):
    scene = lay.library("small")
    images = _load(small_scene, "images.json")
    poses = [Pose.from_json(im["cam_from_world"]) for im in images]
    centres = np.array([p.center for p in poses])
    assert np.all((centres[:, 1] >= 1.4) & (centres[:, 1] <= 1.7))
    for c in centres:
        assert lay.free_of_obstacles(scene, c[0], c[2], 0.29)
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        step = np.linalg.norm((b.center - a.center)[[0, 2]])
        turn = abs(lay.angle_wrap(b.heading_deg - a.heading_deg))
        # Steps of about 0.6-1.0 m, a photo every 15 degrees of turn; a turn is walked
        # (0.2 m between its photos), never made on the spot, so every pair has a baseline.
        assert step <= 1.1 and turn <= 15.5, (step, turn)
        if turn > 1e-3:
            assert step >= 0.2 - 1e-6, (step, turn)
        else:
            assert step > 0.5, step
    # A closed loop: the walk ends a step before where it started.
    assert np.linalg.norm(centres[0, [0, 2]] - centres[-1, [0, 2]]) < 1.1


def test_floorplan_ground_truth(small_scene):
    fp = _load(small_scene, "floorplan.geojson")
    kinds = [f["properties"]["kind"] for f in fp["features"]]
    assert kinds.count("boundary") == 1 and kinds.count("walkable") == 1
    room = shape(
        next(f["geometry"] for f in fp["features"] if f["properties"]["kind"] == "boundary")
    )
    walk = shape(
        next(f["geometry"] for f in fp["features"] if f["properties"]["kind"] == "walkable")
    )
    obstacles = [f for f in fp["features"] if f["properties"]["kind"] == "obstacle"]
    assert len(obstacles) >= 6 and all(f["properties"]["height_m"] > 0.3 for f in obstacles)
    union = shape(obstacles[0]["geometry"]).union(shape(obstacles[1]["geometry"]))
    for f in obstacles[2:]:
        union = union.union(shape(f["geometry"]))
    assert walk.area == pytest.approx(room.area - union.area, rel=1e-9)
    assert room.bounds == (0.0, 0.0, 12.0, 8.0)


def test_route_cases_are_shortest_and_clear(small_scene):
    fp = _load(small_scene, "floorplan.geojson")
    room = shape(
        next(f["geometry"] for f in fp["features"] if f["properties"]["kind"] == "boundary")
    )
    obstacles = [
        shape(f["geometry"]) for f in fp["features"] if f["properties"]["kind"] == "obstacle"
    ]
    routes = _load(small_scene, "routes.json")
    assert len(routes) >= 5
    free = free_space(room, obstacles, 0.25).buffer(1e-5)
    for r in routes:
        plan = [(p[0], p[2]) for p in r["path"]]
        assert plan[0] == pytest.approx((r["from"][0], r["from"][2]))
        assert plan[-1] == pytest.approx((r["to"][0], r["to"][2]))
        assert LineString(plan).within(free)
        assert r["length_m"] == pytest.approx(path_length(plan), abs=1e-3)
        straight = math.dist(plan[0], plan[-1])
        assert r["length_m"] >= straight - 1e-9
        # Keeping 0.25 m from every obstacle: the path never comes closer than that.
        assert min(LineString(plan).distance(o) for o in obstacles) >= 0.25 - 1e-3


def test_gcps_are_true_camera_centres(small_scene):
    images = {im["name"]: im for im in _load(small_scene, "images.json")}
    with open(small_scene / "ground_truth" / "gcp.csv") as f:
        rows = list(csv.DictReader(f))
    assert 4 <= len(rows) <= 8
    for r in rows:
        assert [float(r[k]) for k in "xyz"] == pytest.approx(
            images[r["image"]]["position"], abs=1e-3
        )


def test_blank_and_moved_queries_show_what_they_claim(small_scene):
    scene = lay.library("small")
    for q in _load(small_scene, "queries.json"):
        pose = Pose.from_json(q["cam_from_world"])
        if q["variant"] == "blank":
            # Close to a wall and facing it: the camera's view is filled by that wall.
            c = pose.center
            assert min(c[0], scene.width - c[0], c[2], scene.depth - c[2]) < 0.7
            img = np.asarray(Image.open(small_scene / "queries" / q["name"]).convert("L"), float)
            assert img.std() < 12  # bare plaster, no posters
    moved = scene.with_moved_object()
    label = scene.movable[0]
    before = next(b for b in scene.boxes if b.label == label)
    after = next(b for b in moved.boxes if b.label == label)
    assert not before.footprint.equals(after.footprint)


def test_render_is_deterministic_for_a_seed(small_scene):
    """The saved photo is reproduced bit for bit from the layout, the walk and the seed."""
    scene = lay.library("small")
    shots = mapping_walk(scene, "small", np.random.default_rng([1, 7]))
    images = _load(small_scene, "images.json")
    assert len(shots) == len(images)
    i = 7
    assert Pose.from_json(images[i]["cam_from_world"]).t == pytest.approx(shots[i].pose.t)
    gen._RENDERERS["main"] = Renderer(scene, 1)
    try:
        rgb = gen._render_job(
            ("main", shots[i].pose.R, shots[i].pose.t, gen.Lighting(), [1, 1, i], None)
        )
    finally:
        gen._RENDERERS.clear()
    tmp = small_scene.parent / f".determinism-{i}.jpg"
    gen.save_jpeg(tmp, rgb, gen.CAMERA)
    try:
        assert tmp.read_bytes() == (small_scene / "images" / images[i]["name"]).read_bytes()
    finally:
        tmp.unlink()
    other = Renderer(scene, 2).render(gen.CAMERA, shots[i].pose)
    assert np.abs(other.astype(int) - rgb.astype(int)).mean() > 5  # another seed, other books


def test_photos_have_texture_for_sift(small_scene):
    import cv2

    sift = cv2.SIFT_create()
    counts = []
    names = sorted(p.name for p in (small_scene / "images").iterdir())
    for name in names[::5]:
        gray = cv2.imread(str(small_scene / "images" / name), cv2.IMREAD_GRAYSCALE)
        counts.append(len(sift.detect(gray)))
    # Even a view along a bare stretch of wall keeps some posters and edges in sight.
    assert min(counts) > 300 and np.median(counts) > 1000, counts


def test_cli_reuses_a_render_and_prints_json(small_scene, tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "indoornav",
            "scene",
            "generate",
            "--seed",
            "1",
            "--size",
            "small",
            "--out",
            str(small_scene),
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    meta = json.loads(out.stdout)
    assert meta["counts"]["images"] == len(list((small_scene / "images").iterdir()))
    assert "reusing" in out.stderr
    sheet = tmp_path / "sheet.png"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "indoornav",
            "scene",
            "contact-sheet",
            str(small_scene),
            "--out",
            str(sheet),
        ],
        check=True,
        timeout=60,
    )
    assert sheet.stat().st_size > 10_000


def test_cli_rejects_bad_input(tmp_path):
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "indoornav",
            "scene",
            "generate",
            "--size",
            "huge",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode != 0 and "invalid choice" in bad.stderr
    missing = subprocess.run(
        [sys.executable, "-m", "indoornav", "scene", "contact-sheet", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 2 and "not a rendered scene" in missing.stderr
