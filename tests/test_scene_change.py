"""The generator renders change (issue 18): the same room after K pieces of furniture were
moved, removed or added and one wall's posters replaced, with the new state's ground truth
and a contributor's photos of the changed area (pipeline/scene/change.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from shapely.geometry import Point, box
from shapely.ops import unary_union

from pipeline.scene import layout as lay
from pipeline.scene.change import (
    CLEAR_M,
    MAX_PHOTOS,
    changed_places,
    changed_scene,
    groups,
    refresh_walk,
)
from pipeline.scene.generate import CAMERA, generate_changed, scene_and_walk
from pipeline.scene.render import Lighting, Renderer
from pipeline.scene.trajectory import CLEARANCE

LAYOUTS = [("small", 1), ("full", 1)] + [("varied", s) for s in range(1, 7)]


def _obstacle_labels(scene) -> set[str]:
    return {b.label for b in scene.obstacles}


@pytest.mark.parametrize("size,seed", LAYOUTS)
def test_each_change_is_what_its_record_says(size, seed):
    base, _, _ = scene_and_walk(seed, size)
    for k in (1, 2, 3):
        scene, changes = changed_scene(base, k, seed)
        assert scene == changed_scene(base, k, seed)[0]  # seeded: the same every time
        furniture = [c for c in changes if c["action"] != "posters_replaced"]
        assert len(furniture) == k and changes[-1]["action"] == "posters_replaced"
        (wall,) = changes[-1]["labels"]
        assert next(b for b in scene.boxes if b.label == wall).variant == 1
        before, after = _obstacle_labels(base), _obstacle_labels(scene)
        for c in furniture:
            labels = set(c["labels"])
            if c["action"] == "removed":
                assert labels <= before and not labels & after
            elif c["action"] == "added":
                assert labels <= after and not labels & before
            else:
                assert labels <= before and labels <= after
            if c["after"]:
                # Where it stands now leaves the room walkable around it.
                fp = unary_union([b.footprint for b in scene.obstacles if b.label in labels])
                assert box(*c["after"]).equals_exact(box(*fp.bounds), 1e-3)
                assert scene.room.buffer(-CLEAR_M + 1e-6).contains(fp)
                for b in scene.obstacles:
                    if b.label not in labels:
                        assert b.footprint.distance(fp) >= CLEAR_M - 1e-6, (c, b.label)
        # What no change touched stands where it stood.
        touched = {lab for c in furniture for lab in c["labels"]}
        same = {b.label: b for b in base.obstacles if b.label not in touched}
        assert all(same[b.label] == b for b in scene.obstacles if b.label in same)
        assert set(same) <= after


def test_groups_keep_a_table_with_its_chairs_and_parts():
    gs = groups(lay.library("small"))
    table = next(g for g in gs if any(b.label == "table_1" for b in g))
    labels = {b.label for b in table}
    assert {"table_1", "chair_1a", "chair_1b", "table_1_leg0", "chair_1a_back"} <= labels
    assert all(b.kind not in ("shelf", "pillar") for g in gs for b in g)


@pytest.mark.parametrize("size,seed", LAYOUTS)
def test_refresh_photos_look_at_what_changed_from_free_space(size, seed):
    base, _, _ = scene_and_walk(seed, size)
    scene, changes = changed_scene(base, 2, seed)
    shots = refresh_walk(scene, changes, np.random.default_rng(0))
    places = changed_places(changes)
    assert 12 <= len(shots) <= MAX_PHOTOS
    seen = set()
    for s in shots:
        c = s.pose.center
        assert lay.free_of_obstacles(scene, c[0], c[2], CLEARANCE)
        # Each photo looks at one of the changed places (within 10 degrees in plan).
        d = s.pose.viewing_direction
        offs = []
        for i, p in enumerate(places):
            to = np.array([p[0] - c[0], p[1] - c[2]])
            ang = math.degrees(math.acos(np.clip(to @ d[[0, 2]] / np.linalg.norm(to)
                                                 / np.linalg.norm(d[[0, 2]]), -1, 1)))  # fmt: skip
            offs.append((ang, i))
        ang, i = min(offs)
        assert ang < 10.0
        seen.add(i)
    assert seen == set(range(len(places)))  # every place has its photos


@pytest.fixture(scope="module")
def changed_small(small_scene):
    """Beside the small scene (data/scenes/small-1/changed-2), where tests/test_refresh.py
    reuses it: about a minute to render on 2 cores."""
    out = small_scene / "changed-2"
    return out, generate_changed(out, seed=1, size="small", changed=2)


def test_the_changed_state_is_rendered_with_its_ground_truth(changed_small):
    out, meta = changed_small
    gt = out / "ground_truth"
    images = json.loads((gt / "images.json").read_text())
    queries = json.loads((gt / "queries.json").read_text())
    assert meta["counts"] == {"images": len(images), "queries": len(queries)}
    assert all((out / "images" / im["name"]).is_file() for im in images)
    assert {q["variant"] for q in queries} == {"changed_area", "elsewhere"}
    assert all(q["positive"] for q in queries)
    assert json.loads((gt / "changes.json").read_text()) == meta["changes"]
    # The new floor plan has the furniture where the changes put it.
    fp = json.loads((gt / "floorplan.geojson").read_text())
    obstacles = {f["properties"]["label"]: f for f in fp["features"]
                 if f["properties"]["kind"] == "obstacle"}  # fmt: skip
    for c in meta["changes"]:
        for lab in c["labels"] if c["action"] in ("moved", "added") else []:
            xs = [p[0] for p in obstacles[lab]["geometry"]["coordinates"][0]]
            assert c["after"][0] - 1e-4 <= min(xs) and max(xs) <= c["after"][2] + 1e-4
        for lab in c["labels"] if c["action"] == "removed" else []:
            assert lab not in obstacles
    # Route cases of the new state keep clear of the new furniture.
    walk = [f for f in fp["features"] if f["properties"]["kind"] == "walkable"][0]
    from shapely.geometry import shape

    free = shape(walk["geometry"])
    for r in json.loads((gt / "routes.json").read_text()):
        assert free.buffer(1e-6).contains(Point(r["from"][0], r["from"][2]))
    # Reused, not rendered again.
    assert generate_changed(out, seed=1, size="small", changed=2) == meta


def test_only_what_changed_looks_different(changed_small):
    """Rendered from one pose in the old and the new state: a refresh photo differs where
    the furniture moved; a view of an unchanged part of the room is the same picture; the
    wall whose posters were replaced looks different."""
    out, meta = changed_small
    base, _, _ = scene_and_walk(1, "small")
    scene, changes = changed_scene(base, 2, 1)
    old, new = Renderer(base, 1), Renderer(scene, 1)
    light = Lighting()
    shots = refresh_walk(scene, changes, np.random.default_rng([1, 18, 2, 1]))

    def diff(pose) -> float:
        a = old.render(CAMERA, pose, light).astype(float)
        b = new.render(CAMERA, pose, light).astype(float)
        return float(np.abs(a - b).mean())

    assert diff(shots[0].pose) > 5.0
    from pipeline.geometry import look_pose

    (wall,) = changes[-1]["labels"]
    W, D = base.width, base.depth
    # From the room's middle towards the replaced wall, and towards the opposite one.
    towards = {"wall_west": 180.0, "wall_east": 0.0, "wall_south": -90.0, "wall_north": 90.0}
    opposite = {"wall_west": "wall_east", "wall_east": "wall_west",
                "wall_south": "wall_north", "wall_north": "wall_south"}  # fmt: skip
    spots = [(x, z) for x in np.linspace(1, W - 1, 9) for z in np.linspace(1, D - 1, 7)
             if lay.free_of_obstacles(scene, x, z, 0.5)]  # fmt: skip
    areas = [box(*c[k]).buffer(0.3) for c in changes for k in ("before", "after") if c.get(k)]

    def clear_view(x, z, heading) -> bool:
        # No changed footprint within 60 degrees of the view (what lies behind is unseen).
        for a in areas:
            p = a.centroid
            ang = math.degrees(math.atan2(p.y - z, p.x - x)) - heading
            if abs((ang + 180) % 360 - 180) < 60:
                return False
        return True

    same = [s for s in spots if clear_view(*s, towards[opposite[wall]])]
    at_wall = [s for s in spots if clear_view(*s, towards[wall])]
    assert same and at_wall
    s = same[len(same) // 2]
    assert diff(look_pose((s[0], 1.5, s[1]), towards[opposite[wall]], -3)) < 0.5
    s = at_wall[len(at_wall) // 2]
    assert diff(look_pose((s[0], 1.5, s[1]), towards[wall], 2)) > 3.0
