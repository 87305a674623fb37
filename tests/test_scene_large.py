"""`--size large` (pipeline/scene/layout.py `library("large")`): the mapping benchmark's
600-photo hall, the full library's furniture twice side by side, and the walk through it,
without rendering."""

from __future__ import annotations

from collections import Counter

from pipeline.scene import layout as lay
from pipeline.scene.generate import gcp_count, scene_and_walk
from pipeline.scene.trajectory import CLEARANCE


def test_the_large_hall_is_the_full_library_twice():
    full, large = lay.library("full"), lay.library("large")
    assert (large.width, large.depth, large.height) == (2 * full.width, full.depth, full.height)
    labels = [b.label for b in large.boxes]
    assert len(labels) == len(set(labels))
    # every piece of furniture of the full library, and its twin 25 m east (the west wall
    # case only once: its twin would stand in the middle of the hall)
    kinds = Counter(b.kind for b in large.obstacles)
    assert kinds["shelf"] == 2 * sum(b.kind == "shelf" for b in full.obstacles) - 1
    assert len(large.obstacles) == 2 * len(full.obstacles) - 1
    for b in large.obstacles:
        assert large.room.contains(b.footprint)
    # the two halves share no wall between them: one hall, one floor
    assert large.walkable().geom_type == "Polygon"


def test_the_walk_of_the_large_hall_is_about_600_photos_with_a_gcp_every_50():
    _, full_shots, _ = scene_and_walk(1, "full")
    scene, shots, _ = scene_and_walk(1, "large")
    assert len(full_shots) == 315  # the full library's walk is unchanged
    assert 570 <= len(shots) <= 660
    for s in shots:
        assert lay.free_of_obstacles(scene, s.pose.center[0], s.pose.center[2], CLEARANCE)
    xs = [s.pose.center[0] for s in shots]
    assert min(xs) < 5.0 and max(xs) > scene.width - 5.0  # both halves walked
    assert gcp_count(len(shots)) == 12
    assert gcp_count(315) == 6 and gcp_count(46) == 6  # the other sizes keep their six
