"""`--floors N` (issue 19): a building of `small` storeys joined by a straight stair and a
lift (pipeline/scene/layout.py `building`), the photographer's walk up it
(trajectory.py `building_walk`) and its ground truth per level (generate.py), mostly
without rendering: a handful of photos at a quarter of the resolution."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, box, shape

from pipeline.geometry import Pose, look_pose
from pipeline.scene import generate as gen
from pipeline.scene import layout as lay
from pipeline.scene.render import Camera, Renderer
from pipeline.scene.trajectory import CLEARANCE
from pipeline.shortest_path import VisibilityGraph, free_space, path_length

SMALL_CAM = Camera(width=200, height=150, f=157.0, k=-0.03)  # CAMERA at a quarter


@pytest.fixture(scope="module")
def building() -> lay.Scene:
    return lay.building(2)


@pytest.fixture(scope="module")
def walk():
    return gen.scene_and_walk(1, "small", floors=2)


@pytest.fixture(scope="module")
def truth(tmp_path_factory) -> Path:
    """The two-storey building's ground truth, no photos (generate(render=False))."""
    out = tmp_path_factory.mktemp("building") / "small-2f"
    gen.generate(out, seed=1, size="small", floors=2, render=False)
    return out / "ground_truth"


def _stairs(scene: lay.Scene) -> dict:
    return next(c for c in scene.connectors if c["kind"] == "stairs")


def test_two_storeys_a_slab_with_an_opening_over_the_stairs(building):
    scene = building
    assert scene.levels == (0.0, 3.4) and scene.floors == 2
    assert scene.storey_height == 3.0 and scene.height == pytest.approx(6.4)
    st = _stairs(scene)
    opening = box(*st["footprint"])
    _, _, x1, z1 = st["footprint"]
    assert scene.openings == ((1, tuple(st["footprint"])),)
    # The slab between the floors (y 3.0-3.4) covers the whole plan but the opening.
    slab = [b for b in scene.boxes if b.kind == "slab"]
    assert all((b.min[1], b.max[1]) == (3.0, 3.4) for b in slab)
    cover = shapely.union_all([b.footprint for b in slab]).intersection(scene.room)
    assert cover.area == pytest.approx(scene.room.area - opening.area, abs=1e-9)
    assert cover.intersection(opening).area < 1e-9
    # The steps fill the opening's footprint, on floor 0.
    steps = sorted((b for b in scene.boxes if b.kind == "stairs"), key=lambda b: b.min[2])
    assert len(steps) == st["risers"] - 1 == 16
    assert shapely.union_all([b.footprint for b in steps]).symmetric_difference(opening).area < 1e-9
    assert {b.level for b in steps} == {0} and all(b.obstacle for b in steps)
    # Each tread 0.2 m above the last, 0.28 m further; the last riser reaches floor 1.
    for k, b in enumerate(steps, start=1):
        assert b.min[1] == 0.0 and b.max[1] == pytest.approx(0.2 * k)
        assert b.max[2] - b.min[2] == pytest.approx(0.28)
        assert b.max[0] - b.min[0] == pytest.approx(1.1)
    assert steps[-1].max[1] + st["rise_m"] == pytest.approx(scene.levels[1])
    assert [b.min[2] for b in steps[1:]] == pytest.approx([b.max[2] for b in steps[:-1]])
    # Against the west wall, and the plan's opening is railed upstairs.
    assert steps[0].min[0] == 0.0
    rails = [b for b in scene.obstacles_on(1) if b.kind == "railing"]
    assert rails and all(b.min[1] == 3.4 and b.max[1] == pytest.approx(4.4) for b in rails)
    railed = shapely.union_all([r.footprint for r in rails])
    assert opening.buffer(0.06, join_style="mitre").contains(railed)
    # ... on its open side and its foot's end; the top end is where the stair arrives.
    assert not railed.intersects(LineString([(0.0, z1 + 0.01), (x1 - 0.01, z1 + 0.01)]))


def test_a_lift_on_every_floor_and_the_floors_differ(building):
    scene = building
    lifts = [b for b in scene.boxes if b.kind == "lift"]
    assert sorted(b.level for b in lifts) == [0, 1]
    assert lifts[0].footprint.equals(lifts[1].footprint)
    for b in lifts:
        y0 = scene.levels[b.level]
        assert (b.min[1], b.max[1]) == pytest.approx((y0, y0 + 3.0))
        assert b.obstacle and b.faces.get("nz") == "lift_door"
    # Corner of the room: against two walls.
    assert lifts[0].max[0] == scene.width and lifts[0].max[2] == scene.depth
    # Floor 0 is the small library's furniture (same boxes); floor 1 other furniture.
    small = lay.library("small")
    kept = {b.label: b for b in scene.boxes}
    assert all(kept[b.label] == b for b in small.boxes if b.kind != "ceiling")
    shelves0 = {b.footprint.wkt for b in scene.obstacles_on(0) if b.kind == "shelf"}
    shelves1 = {b.footprint.wkt for b in scene.obstacles_on(1) if b.kind == "shelf"}
    assert shelves0 and shelves1 and not shelves0 & shelves1
    labels = [b.label for b in scene.boxes]
    assert len(labels) == len(set(labels))  # textures are seeded per label: floors differ


def test_plans_per_level(building):
    scene = building
    st = _stairs(scene)
    stair, lift = box(*st["footprint"]), box(*lay.LIFT)
    for k in (0, 1):
        walk = scene.walkable(k)
        assert walk.intersection(stair).area < 1e-9  # steps below, the opening above
        assert walk.intersection(lift).area < 1e-9
    # Floor 0's furniture does not block floor 1 and the other way round.
    desk = next(b for b in scene.boxes if b.label == "desk").footprint
    assert scene.walkable(1).contains(desk) and not scene.walkable(0).intersects(desk.buffer(-0.01))
    # The one-floor rule is untouched: level None is every obstacle.
    small = lay.library("small")
    assert small.walkable().equals(small.walkable(0))
    assert small.blocked_on(None) == small.blocked_on(0)
    # Each foot of the stair and of the lift is where an agent can stand on its floor.
    for c in scene.connectors:
        for key, level in (("foot_a", c["level_a"]), ("foot_b", c["level_b"])):
            free = free_space(scene.room, scene.blocked_on(level), gen.AGENT_RADIUS)
            assert free.contains(Point(c[key])), (c["label"], key)
    assert st["length_m"] == pytest.approx(
        2 * st["approach_m"] + math.hypot(16 * 0.28, 17 * 0.2), abs=1e-6
    )


def test_three_storeys_stack_their_stairs_on_alternate_walls():
    scene = lay.building(3)
    assert scene.levels == (0.0, 3.4, 6.8)
    stairs = [c for c in scene.connectors if c["kind"] == "stairs"]
    assert [(c["level_a"], c["level_b"]) for c in stairs] == [(0, 1), (1, 2)]
    assert stairs[0]["footprint"][0] == 0.0 and stairs[1]["footprint"][2] == scene.width
    for k in range(3):
        assert scene.walkable(k).geom_type == "Polygon"  # each floor in one piece
    _, shots, _ = gen.scene_and_walk(1, "small", floors=3)
    assert {s.level for s in shots} == {0, 1, 2}


def test_the_walk_loops_each_floor_and_climbs_the_stairs(walk):
    scene, shots, _ = walk
    segments = [s.segment for s in shots]
    order = [seg for k, seg in enumerate(segments) if k == 0 or seg != segments[k - 1]]
    assert order == ["floor0_loop", "stairs_up", "floor1_loop"]
    st = _stairs(scene)
    x0, z0, x1, z1 = st["footprint"]
    for s in shots:
        c = s.pose.center
        assert 1.2 <= c[1] - s.ground <= 1.8, (s.segment, c, s.ground)
        assert s.level == scene.level_of(s.ground)
        if s.segment.endswith("_loop"):
            assert s.ground == scene.levels[s.level]
            assert lay.free_of_obstacles(scene, c[0], c[2], CLEARANCE, s.level)
    climb = [s for s in shots if s.segment == "stairs_up"]
    on_steps = climb[1:-1]
    assert len(on_steps) >= 8  # a photo every step or two
    assert climb[0].ground == 0.0 and climb[-1].ground == 3.4 and climb[-1].level == 1
    grounds = [s.ground for s in climb]
    assert grounds == sorted(grounds) and len(set(grounds)) == len(grounds)
    for s in on_steps:
        c = s.pose.center
        assert x0 < c[0] < x1 and z0 < c[2] < z1
        k = round((c[2] - z0) / st["going_m"] + 0.5)
        assert s.ground == pytest.approx(k * st["rise_m"])  # standing on its tread
        # Looking up the flight or at the stairwell's walls, never back down.
        assert abs(lay.angle_wrap(s.pose.heading_deg - 90.0)) <= 35.0
    assert max(s.pose.center[1] for s in shots if s.level == 0 and s.segment != "stairs_up") < 1.8
    assert min(s.pose.center[1] for s in shots if s.segment == "floor1_loop") > 3.4 + 1.2
    # Same seed, same walk.
    again = gen.scene_and_walk(1, "small", floors=2)[1]
    assert [s.pose.to_json() for s in again] == [s.pose.to_json() for s in shots]


def test_ground_truth_says_the_level(truth, walk):
    scene, shots, _ = walk
    meta = json.loads((truth / "scene.json").read_text())
    assert meta["floors"] == 2 and meta["levels"] == [0.0, 3.4] and meta["rendered"] is False
    assert {c["kind"] for c in meta["connectors"]} == {"stairs", "lift"}
    images = json.loads((truth / "images.json").read_text())
    assert len(images) == len(shots) == meta["counts"]["images"]
    for im, s in zip(images, shots, strict=True):
        assert (im["level"], im["ground_y"], im["segment"]) == (s.level, s.ground, s.segment)
        assert im["position"][1] - im["ground_y"] == pytest.approx(1.55, abs=0.15)
    assert {im["level"] for im in images} == {0, 1}
    boxes = json.loads((truth / "boxes.json").read_text())
    assert {b["level"] for b in boxes} == {0, 1}
    # The floor plan: one boundary and one walkable per level, the obstacles of that level.
    fp = json.loads((truth / "floorplan.geojson").read_text())
    assert all("level" in f["properties"] for f in fp["features"])
    for k in (0, 1):
        feats = [f for f in fp["features"] if f["properties"]["level"] == k]
        kinds = [f["properties"]["kind"] for f in feats]
        assert kinds.count("boundary") == 1 and kinds.count("walkable") == 1
        room = shape(next(f["geometry"] for f in feats if f["properties"]["kind"] == "boundary"))
        walkable = shape(
            next(f["geometry"] for f in feats if f["properties"]["kind"] == "walkable")
        )
        obstacles = [shape(f["geometry"]) for f in feats if f["properties"]["kind"] == "obstacle"]
        assert walkable.area == pytest.approx(room.area - shapely.union_all(obstacles).area)
        assert all(f["properties"]["height_m"] > 0.3 for f in feats
                   if f["properties"]["kind"] == "obstacle")  # fmt: skip
        objects = {f["properties"].get("object") for f in feats}
        assert "lift" in objects
        assert ("stairs" if k == 0 else "opening") in objects
    stairs = [f for f in fp["features"] if f["properties"]["kind"] == "stairs"]
    assert len(stairs) == 1
    p = stairs[0]["properties"]
    assert (p["level_a"], p["level_b"]) == (0, 1) and p["length_m"] > 5.0
    # Queries on both floors, each at its floor's height; negatives outside are no level.
    queries = json.loads((truth / "queries.json").read_text())
    assert {q["level"] for q in queries if q["positive"]} == {0, 1}
    for q in queries:
        if q["room"] == scene.name:
            c = q["position"]
            assert 1.2 <= c[1] - scene.levels[q["level"]] <= 1.8
            assert lay.free_of_obstacles(scene, c[0], c[2], CLEARANCE - 0.01, q["level"])
        else:
            assert q["level"] is None


def test_routes_across_floors_climb_the_stairs(truth):
    routes = json.loads((truth / "routes.json").read_text())
    fp = json.loads((truth / "floorplan.geojson").read_text())
    meta = json.loads((truth / "scene.json").read_text())
    st = next(c for c in meta["connectors"] if c["kind"] == "stairs")
    lift = next(c for c in meta["connectors"] if c["kind"] == "lift")
    graphs = {}
    for k in (0, 1):
        feats = [f for f in fp["features"] if f["properties"].get("level") == k]
        room = shape(next(f["geometry"] for f in feats if f["properties"]["kind"] == "boundary"))
        obs = [shape(f["geometry"]) for f in feats if f["properties"]["kind"] == "obstacle"]
        graphs[k] = VisibilityGraph.build(free_space(room, obs, 0.25))

    def d(level, a, b):
        return graphs[level].shortest(np.asarray(a, float), np.asarray(b, float))[0]

    across = [r for r in routes if r["levels"][0] != r["levels"][1]]
    same = [r for r in routes if r["levels"][0] == r["levels"][1]]
    assert len(across) >= 3 and {r["levels"][0] for r in same} == {0, 1}
    for r in routes:
        la, lb = r["levels"]
        assert r["from"][1] == meta["levels"][la] and r["to"][1] == meta["levels"][lb]
        assert r["path"][0] == pytest.approx(r["from"]) and r["path"][-1] == pytest.approx(r["to"])
        # The route's length is its 3-D polyline's.
        assert r["length_m"] == pytest.approx(path_length(r["path"]), abs=1e-3)
    for r in across:
        la, lb = r["levels"]
        a, b = [r["from"][0], r["from"][2]], [r["to"][0], r["to"][2]]
        lo, hi, p, q = (la, lb, a, b) if la < lb else (lb, la, b, a)
        legs = d(lo, p, st["foot_a"]) + d(hi, st["foot_b"], q)
        assert r["via"] == "stairs"
        assert r["length_m"] == pytest.approx(legs + st["length_m"], abs=1e-4)
        assert r["length_m"] > math.dist(a, b) + st["slope_m"]
        # It climbs the stair's pitch line from its bottom to its top.
        ys = [pt[1] for pt in r["path"]]
        assert sorted({round(y, 3) for y in ys}) == [0.0, 3.4]
        line = [pt for pt in r["path"] if pt[1] not in (0.0, 3.4)]
        assert line == []  # the pitch line is one segment: bottom (y 0) to top (y 3.4)
        seg = [(i, i + 1) for i in range(len(ys) - 1) if ys[i] != ys[i + 1]]
        assert len(seg) == 1
        i, j = seg[0]
        assert math.dist(r["path"][i], r["path"][j]) == pytest.approx(st["slope_m"], abs=1e-4)
        # Each floor's part of the path (to the stair's foot, on from its top foot) keeps
        # to that floor's free space; the approach to the pitch line is straight on.
        for part, level in ((r["path"][:i], la), (r["path"][j + 1 :], lb)):
            plan = [(pt[0], pt[2]) for pt in part]
            assert all(pt[1] == meta["levels"][level] for pt in part)
            assert LineString(plan).within(graphs[level].free.buffer(1e-4))
        feet = {tuple(st["foot_a"]), tuple(st["foot_b"])}
        assert {
            (r["path"][i - 1][0], r["path"][i - 1][2]),
            (r["path"][j + 1][0], r["path"][j + 1][2]),
        } == feet
        # By the lift instead (avoid: stairs): its legs plus the ride.
        alt = r["avoid_stairs"]
        legs = d(lo, p, lift["foot_a"]) + d(hi, lift["foot_b"], q)
        assert alt["via"] == "lift" and alt["length_m"] == pytest.approx(legs + 3.4, abs=1e-4)


def test_cli_floors_flag(tmp_path, monkeypatch, capsys):
    from indoornav.cli import main

    calls = []
    real = gen.generate

    def ground_truth_only(out, **kw):
        calls.append(kw)
        return real(out, **kw, render=False)

    monkeypatch.setattr(gen, "generate", ground_truth_only)
    out = tmp_path / "b"
    assert main(["scene", "generate", "--floors", "2", "--out", str(out), "--json"]) == 0
    assert calls[-1]["floors"] == 2
    assert json.loads(capsys.readouterr().out)["floors"] == 2
    assert (out / "ground_truth" / "routes.json").is_file()
    # N = 1 (the default): generate is called as before, without the keyword.
    assert main(["scene", "generate", "--out", str(tmp_path / "one"), "--json"]) == 0
    assert "floors" not in calls[-1]
    assert main(["scene", "generate", "--floors", "2", "--size", "full", "--out",
                 str(tmp_path / "x")]) == 2  # fmt: skip
    assert main(["scene", "generate", "--floors", "0", "--out", str(tmp_path / "x")]) == 2


def test_a_few_photos_of_the_stairs_and_the_upper_floor(walk, tmp_path):
    """Six photos at 200x150: each textured, the upper floor lit like the lower one, the
    lift's doors showing their floor's number."""
    scene, shots, _ = walk
    r = Renderer(scene, 1)
    climb = [k for k, s in enumerate(shots) if s.segment == "stairs_up"]
    up = [k for k, s in enumerate(shots) if s.segment == "floor1_loop"]
    down = [k for k, s in enumerate(shots) if s.segment == "floor0_loop"]
    picks = {"foot": climb[0], "mid": climb[len(climb) // 2], "f0": down[10], "f1": up[10]}
    imgs = {k: r.render(SMALL_CAM, shots[i].pose) for k, i in picks.items()}
    for name, img in imgs.items():
        gray = img.mean(axis=2)
        assert 60 < gray.mean() < 230 and gray.std() > 15, name
        assert (gray < 5).mean() < 0.01, name  # no ray leaves the building
    # Each floor is lit by its own lamps only: floor 1 about as bright as floor 0.
    assert abs(imgs["f1"].mean() - imgs["f0"].mean()) < 40
    # From the stair's foot, the steps ahead fill the lower middle with treads and risers.
    low = imgs["foot"][90:, 60:140].astype(float).mean(axis=2)
    assert low.std() > 8
    # The lift's doors on each floor, seen from 1.6 m in front: the two differ (number).
    doors = []
    for k in (0, 1):
        c = (11.4, scene.levels[k] + 1.5, 6.8 - 1.6)
        doors.append(r.render(SMALL_CAM, look_pose(c, 90.0, -5.0, 0.0)).astype(float))
    assert np.abs(doors[0] - doors[1]).mean() > 1.0
    assert all(d.std() > 10 for d in doors)
    # The floor-0 floor is shaded exactly as in the one-floor small library: the lamps
    # upstairs do not shine through the slab.
    small = Renderer(lay.library("small"), 1)
    i_b = [b.label for b in scene.boxes].index("floor") * 6 + 2  # its py face
    i_s = [b.label for b in small.scene.boxes].index("floor") * 6 + 2
    light = gen.Lighting()
    np.testing.assert_allclose(r._lightmaps(light)[i_b], small._lightmaps(light)[i_s])
    assert Pose.from_json(shots[0].pose.to_json()).t == pytest.approx(shots[0].pose.t)


def test_the_contact_sheet_plan_draws_each_level(truth):
    from pipeline.scene.contact_sheet import draw_floorplan

    both = draw_floorplan(truth)
    one = draw_floorplan(truth, level=1)
    assert both.shape[0] == one.shape[0] and both.shape[1] > 2 * one.shape[1]
    # The stair's outline (orange) on both plans, beside the lift's (blue).
    orange = np.all(one == (0, 140, 255), axis=-1)
    assert orange.sum() > 100
