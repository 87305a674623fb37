"""`--size varied` layouts (pipeline/scene/layout.py `varied`) and the photographer's walk
through them (generate.py `scene_and_walk`), for seeds 1..12, without rendering."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from pipeline.scene import layout as lay
from pipeline.scene.generate import AGENT_RADIUS, route_cases, scene_and_walk
from pipeline.scene.trajectory import CLEARANCE

SEEDS = range(1, 13)
STRUCTURE = ("wall", "floor", "ceiling")
DEFAULT_FLOOR = lay.Scene("x", 1, 1, 1, (), ()).floor_rgb


@pytest.fixture(scope="module")
def varied_scenes() -> dict[int, tuple]:
    return {seed: scene_and_walk(seed, "varied")[:2] for seed in SEEDS}


def _furniture(scene: lay.Scene) -> list[lay.Box]:
    return [b for b in scene.boxes if b.kind not in STRUCTURE]


def _density(seed: int, scene: lay.Scene) -> str:
    """The density `varied` drew for this scene: the attempt that gave it, and the draws
    before the density's, replayed (checked against the room's size they also give)."""
    for attempt in range(100):
        if lay.varied(seed, attempt) == scene:
            rng = np.random.default_rng([seed, 11, attempt])
            W = float(rng.uniform(11.0, 19.0))
            D = float(np.clip(W / rng.uniform(1.2, 2.0), 8.0, 12.5))
            H = float(rng.uniform(2.7, 3.3))
            assert (scene.width, scene.depth, scene.height) == (W, D, H), "replay out of step"
            return str(rng.choice(list(lay.DENSITY)))
    raise AssertionError(f"no attempt of seed {seed} gives this scene")


def test_furniture_lies_inside_the_room(varied_scenes):
    for seed, (scene, _) in varied_scenes.items():
        room = scene.room
        assert scene.obstacles, seed
        for b in _furniture(scene):
            assert room.covers(b.footprint), (seed, b.label, b.min, b.max)
            assert 0.0 <= b.min[1] < b.max[1] <= scene.height, (seed, b.label)
        # Obstacles do not overlap one another, but for a chair tucked under its table.
        obs = scene.obstacles
        for i, a in enumerate(obs):
            for b in obs[i + 1 :]:
                if {a.kind, b.kind} == {"table", "chair"}:
                    continue
                assert a.footprint.intersection(b.footprint).area < 1e-9, (seed, a.label, b.label)
        assert len({b.label for b in scene.boxes}) == len(scene.boxes), seed


def test_every_camera_stands_in_free_space(varied_scenes):
    for seed, (scene, shots) in varied_scenes.items():
        assert len(shots) >= 100, seed  # measured 149-300
        for s in shots:
            x, y, z = s.pose.center
            assert lay.free_of_obstacles(scene, x, z, CLEARANCE), (seed, s.segment, x, z)
            assert 1.3 < y < 1.8
        # The walk covers both loops and (when the layout has them) the aisles.
        segments = {s.segment for s in shots}
        assert {"loop_ccw", "loop_cw"} <= segments, seed
        assert ("aisle" in segments) == bool(scene.aisles), seed


def test_blank_spans_are_free_of_wall_furniture(varied_scenes):
    for seed, (scene, _) in varied_scenes.items():
        assert [w for w, _, _ in scene.blank_spans] == ["wall_east", "wall_south"]
        for wall, a, b in scene.blank_spans:
            assert b - a == pytest.approx(1.4)
            # Along the face's texture columns (generate.make_queries): +z from z = 0 on
            # the east wall, +x from x = -0.2 on the south wall; 0.6 m out from the wall.
            if wall == "wall_east":
                strip = box(scene.width - 0.6, a, scene.width, b)
            else:
                strip = box(a - 0.2, 0.0, b - 0.2, 0.6)
            assert scene.room.covers(strip), (seed, wall)
            hit = [f.label for f in _furniture(scene) if f.footprint.intersection(strip).area > 0]
            assert not hit, (seed, wall, hit)


def test_layouts_differ_and_cover_the_promised_kinds(varied_scenes):
    scenes = {seed: sc for seed, (sc, _) in varied_scenes.items()}
    sizes = {(round(sc.width, 3), round(sc.depth, 3)) for sc in scenes.values()}
    counts = {len(sc.obstacles) for sc in scenes.values()}
    assert len(sizes) == len(scenes)  # every room its own size
    assert len(counts) > 3  # measured 7 to 28 obstacles
    widths = [sc.width for sc in scenes.values()]
    assert min(widths) < 13 < 17 < max(widths)  # measured 11.45 .. 18.89

    kinds = set()
    shelf_lengths = []
    tables_with_chairs = 0
    for sc in scenes.values():
        kinds |= {b.kind for b in sc.obstacles}
        for b in sc.obstacles:
            if b.label.startswith("shelf_"):  # free-standing bookcases, not wall cases
                shelf_lengths.append(max(b.max[0] - b.min[0], b.max[2] - b.min[2]))
        tables = [b.footprint for b in sc.obstacles if b.kind == "table"]
        chairs = [b.footprint for b in sc.obstacles if b.kind == "chair"]
        tables_with_chairs += sum(any(t.distance(c) < 0.4 for c in chairs) for t in tables)
    assert {"table", "chair", "cabinet", "shelf"} <= kinds
    assert tables_with_chairs >= 12  # measured 31 of 33 tables
    assert min(shelf_lengths) <= 2.0 and max(shelf_lengths) >= 3.5  # measured 1.57 / 5.57
    assert {sc.name for sc in scenes.values()} == {f"library-varied-{s}" for s in SEEDS}

    densities = {seed: _density(seed, sc) for seed, sc in scenes.items()}
    assert {"dense", "sparse"} <= set(densities.values()), densities  # 5 dense; 4, 6, 9 sparse

    # Floors darker and lighter than small/full's default, within the clip range.
    tones = [sum(sc.floor_rgb) / sum(DEFAULT_FLOOR) for sc in scenes.values()]
    assert min(tones) < 0.7 and max(tones) > 1.1, tones  # measured 0.49 .. 1.14
    assert all(30 <= c <= 235 for sc in scenes.values() for c in sc.floor_rgb)


def test_same_seed_same_layout_and_walk(varied_scenes):
    for seed in (3, 8):
        scene, shots, _ = scene_and_walk(seed, "varied")
        first, first_shots = varied_scenes[seed]
        assert scene == first
        assert [s.segment for s in shots] == [s.segment for s in first_shots]
        for a, b in zip(shots, first_shots, strict=True):
            assert np.array_equal(a.pose.R, b.pose.R) and np.array_equal(a.pose.t, b.pose.t)
    assert lay.varied(3) == lay.varied(3) != lay.varied(3, attempt=1)
    assert varied_scenes[3][0] != varied_scenes[4][0]


@pytest.mark.parametrize("seed", [2, 7])
def test_route_cases_are_at_least_the_straight_line(varied_scenes, seed):
    scene = varied_scenes[seed][0]
    cases = route_cases(scene, 8, np.random.default_rng(seed))
    assert len(cases) == 8
    for c in cases:
        a = np.array([c["from"][0], c["from"][2]])
        b = np.array([c["to"][0], c["to"][2]])
        straight = float(np.linalg.norm(a - b))
        assert straight >= 3.0
        assert c["length_m"] >= straight - 1e-4, c["id"]
        path = np.array([[p[0], p[2]] for p in c["path"]])
        assert np.allclose(path[0], a, atol=1e-4) and np.allclose(path[-1], b, atol=1e-4)
        poly_len = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        assert poly_len == pytest.approx(c["length_m"], abs=1e-3)
        for p in (a, b):
            assert lay.free_of_obstacles(scene, *p, AGENT_RADIUS), c["id"]
        # Clear of every obstacle by the agent radius (less rounding).
        line = shapely.LineString(path)
        for o in scene.obstacles:
            assert line.distance(o.footprint) >= AGENT_RADIUS - 0.01, (c["id"], o.label)
    # Some case has to go around furniture (measured up to 1.05 x the straight line).
    assert any(c["length_m"] > math.dist(c["from"], c["to"]) + 0.05 for c in cases)
