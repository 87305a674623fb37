"""The exact shortest path behind the ground-truth route lengths."""

import math

import numpy as np
import pytest
from shapely.geometry import LineString, box

from pipeline.shortest_path import VisibilityGraph, free_space, path_length


def test_straight_line_when_visible():
    free = free_space(box(0, 0, 10, 5), [], 0.25)
    length, path = VisibilityGraph.build(free).shortest((1, 1), (9, 4))
    assert length == pytest.approx(math.hypot(8, 3))
    assert len(path) == 2


def test_detour_around_a_wall_matches_the_analytic_length():
    # A thin wall from z=0 to z=4 at x=5 in a 10 x 6 room; r = 0.5. The optimum wraps the
    # wall's grown end: two tangents and an arc of radius r around (5, 4).
    r = 0.5
    wall = box(4.95, 0, 5.05, 4.0)
    free = free_space(box(0, 0, 10, 6), [wall], r, quad_segs=64)
    a, b = np.array([2.0, 1.0]), np.array([8.0, 1.0])
    length, path = VisibilityGraph.build(free).shortest(a, b)
    assert length == pytest.approx(path_length(path))
    assert LineString(path).within(free.buffer(1e-5))
    # Analytic: corners of the grown wall at (4.95, 4) and (5.05, 4), each a circle of r.
    c1 = np.array([4.95, 4.0])  # the left corner; the right one mirrors it
    d = np.linalg.norm(c1 - a)
    tangent = math.sqrt(d * d - r * r)
    ang_a = math.atan2(*(c1 - a)[::-1]) + math.asin(r / d)  # direction of the tangent
    arc = 2 * ang_a  # the path turns from that direction to horizontal over the top, and back
    exact = 2 * tangent + r * arc + 0.1
    assert length == pytest.approx(exact, rel=2e-3)
    assert length <= exact + 1e-9  # the inscribed polygon never overestimates


def test_unreachable_goal_is_infinite():
    room = box(0, 0, 10, 4)
    free = free_space(room, [box(4.8, -1, 5.2, 5)], 0.25)
    length, path = VisibilityGraph.build(free).shortest((1, 2), (9, 2))
    assert math.isinf(length) and len(path) == 0


def test_start_outside_free_space_is_an_error():
    free = free_space(box(0, 0, 5, 5), [box(2, 2, 3, 3)], 0.25)
    with pytest.raises(ValueError, match="not in the free space"):
        VisibilityGraph.build(free).shortest((2.5, 2.5), (0.5, 0.5))
