"""`--size tworooms` (pipeline/scene/layout.py `tworooms`): the scene made to fragment,
two rooms joined by a bare corridor, and the photographer's walk through it, without
rendering."""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, box

from pipeline.scene import layout as lay
from pipeline.scene.generate import AGENT_RADIUS, route_cases, scene_and_walk
from pipeline.scene.trajectory import CLEARANCE

CORRIDOR = box(8.0, 3.3, 10.0, 4.7)  # x, z


def test_the_rooms_meet_only_through_the_corridor():
    scene = lay.tworooms()
    walkable = scene.walkable()
    assert walkable.geom_type == "Polygon"  # one floor: the corridor joins the rooms
    # The partition blocks every other way across x = 8..10.
    across = walkable.intersection(box(8.0, 0.0, 10.0, scene.depth))
    assert abs(across.area - CORRIDOR.area) < 1e-9
    west, east = box(0, 0, 8, scene.depth), box(10, 0, scene.width, scene.depth)
    for room in (west, east):
        furniture = [b for b in scene.obstacles if not b.label.startswith("partition")]
        assert any(room.contains(b.footprint) for b in furniture)


def test_the_walk_loops_each_room_and_crosses_the_corridor_once():
    scene, shots, _ = scene_and_walk(1, "tworooms")
    segments = [s.segment for s in shots]
    # Room A, then the corridor, then room B: one pass, in capture order.
    order = [seg for k, seg in enumerate(segments) if k == 0 or seg != segments[k - 1]]
    assert order == ["room_a", "corridor", "room_b"]
    for s in shots:
        assert lay.free_of_obstacles(scene, s.pose.center[0], s.pose.center[2], CLEARANCE)
    xs = {seg: [s.pose.center[0] for s in shots if s.segment == seg] for seg in set(segments)}
    assert max(xs["room_a"]) < 8.0 < 10.0 < min(xs["room_b"])
    # Only a few photos stand in the corridor itself: the thin link between the rooms.
    inside = [x for x in xs["corridor"] if 8.0 <= x <= 10.0]
    assert 1 <= len(inside) <= 4
    assert sum(seg == "corridor" for seg in segments) < 0.2 * len(shots)


def test_routes_between_the_rooms_pass_the_corridor():
    scene, _, rng = scene_and_walk(1, "tworooms")
    cases = route_cases(scene, 12, rng)
    crossing = [c for c in cases if (c["from"][0] < 8.0) != (c["to"][0] < 8.0)]
    assert crossing, "no route case joins the rooms"
    for c in crossing:
        path = LineString([(p[0], p[2]) for p in c["path"]])
        assert path.intersects(CORRIDOR)
        straight = np.hypot(c["to"][0] - c["from"][0], c["to"][2] - c["from"][2])
        assert c["length_m"] >= straight - 1e-6
        assert c["agent_radius_m"] == AGENT_RADIUS
