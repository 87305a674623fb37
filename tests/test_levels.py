"""Levels of a multi-storey map (issue 19): found from camera heights, stairs from the stair
photos' track, routes across floors (pipeline/navigation/levels.py). Synthetic, no rendering."""

from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import box

from pipeline.navigation.levels import (
    LIFT_WAIT_EQUIV_M,
    Connector,
    LevelParams,
    MultiLevelRouter,
    detect_levels,
    find_connectors,
    level_change_instruction,
    refine_floor,
)
from pipeline.navigation.navmesh import build_navmesh
from pipeline.navigation.route import RouteError, Router

STOREY_M = 3.2
# The stairs: from (18, 5) on floor 0 to (12, 5) on floor 1, 8 steps of 0.75 m x 0.4 m.
STAIR_BOTTOM = (18.0, 5.0)
STAIR_TOP = (12.0, 5.0)
STAIR_STEPS = 8


def _floor_walk(rng, n, floor_y, start, end):
    """n hand-held cameras (1.2-1.8 m up, noisy) on a walk over a 20 x 10 m floor that
    starts and ends at the given plan points."""
    t = np.linspace(0, 1, n)
    x = np.interp(t, [0, 0.3, 0.6, 1], [start[0], 3.0, 10.0, end[0]])
    z = np.interp(t, [0, 0.3, 0.6, 1], [start[1], 2.0, 8.0, end[1]])
    y = floor_y + np.clip(rng.normal(1.5, 0.1, n), 1.2, 1.8) + rng.normal(0, 0.03, n)
    return np.stack([x, y, z], 1)


def _stairs(rng, up: bool):
    k = np.arange(1, STAIR_STEPS)
    f = k / STAIR_STEPS
    x = STAIR_BOTTOM[0] + f * (STAIR_TOP[0] - STAIR_BOTTOM[0])
    z = np.full(len(k), STAIR_BOTTOM[1])
    y = f * STOREY_M + rng.normal(1.5, 0.05, len(k))
    cams = np.stack([x, y, z], 1)
    return cams if up else cams[::-1]


def two_storeys(seed=0):
    """Floor 0 -> up the stairs -> floor 1 -> down the same stairs -> floor 0, in capture
    order; returns (centres shuffled, order restoring capture order, stair rows)."""
    rng = np.random.default_rng(seed)
    parts = [
        _floor_walk(rng, 40, 0.0, (2.0, 5.0), STAIR_BOTTOM),
        _stairs(rng, up=True),
        _floor_walk(rng, 40, STOREY_M, STAIR_TOP, STAIR_TOP),
        _stairs(rng, up=False),
        _floor_walk(rng, 20, 0.0, STAIR_BOTTOM, (2.0, 8.0)),
    ]
    capture = np.concatenate(parts)
    is_stair = np.concatenate([np.full(len(p), i in (1, 3)) for i, p in enumerate(parts)])
    perm = rng.permutation(len(capture))  # rows as a reconstruction lists them
    centres = capture[perm]
    order = np.argsort(perm)  # centres[order] is the capture order
    return centres, order, is_stair[perm]


def test_two_storeys_give_two_levels_and_one_stairs_connector():
    centres, order, is_stair = two_storeys()
    levels = detect_levels(centres, order)
    assert len(levels) == 2
    assert [lv.index for lv in levels] == [0, 1]
    assert abs(levels[0].floor_y - 0.0) < 0.15
    assert abs(levels[1].floor_y - STOREY_M) < 0.15
    # Stair cameras away from both floors are unlabelled; floor cameras are all labelled.
    ys = centres[:, 1]
    mid_stairs = is_stair & (ys > 1.5 + 0.6) & (ys < STOREY_M + 1.5 - 0.6)
    assert mid_stairs.sum() >= 8
    assert np.all(levels.labels[mid_stairs] == -1)
    assert np.all(levels.labels[~is_stair] >= 0)
    assert np.all(levels.labels[~is_stair & (ys < 2.5)] == 0)
    assert np.all(levels.labels[~is_stair & (ys > 2.5)] == 1)
    assert len(levels[0].camera_ids) + len(levels[1].camera_ids) == np.sum(levels.labels >= 0)

    conns = find_connectors(centres, levels.labels, levels, order)
    assert len(conns) == 1  # up and down the same stairs: merged
    c = conns[0]
    assert (c.kind, c.level_a, c.level_b, c.n_tracks) == ("stairs", 0, 1, 2)
    # The feet are the last floor camera before the stairs (the first step or two may still
    # count as the floor) and the first one after them.
    assert math.dist(c.foot_a, STAIR_BOTTOM) < 1.6
    assert math.dist(c.foot_b, STAIR_TOP) < 1.6
    # The length is the walk between the feet: at least the straight 3D line, and not much
    # more (the stair cameras' feet are noisy).
    straight = math.hypot(math.dist(c.foot_a, c.foot_b), STOREY_M)
    assert straight - 1e-9 <= c.length_m < 1.1 * straight


def test_without_order_connectors_follow_row_order():
    centres, order, _ = two_storeys()
    levels = detect_levels(centres[order])  # rows already in capture order
    conns = find_connectors(centres[order], levels.labels, levels)
    assert len(conns) == 1 and conns[0].n_tracks == 2


def test_a_photo_held_high_between_floor_photos_joins_the_floor():
    centres, order, _ = two_storeys()
    capture = centres[order].copy()
    capture[10, 1] = 1.5 + 0.55  # held up high, mid-way through the floor-0 walk
    assert detect_levels(capture).labels[10] == -1  # no order: not in the band
    assert detect_levels(capture, np.arange(len(capture))).labels[10] == 0


def test_one_floor_is_level_zero_with_every_camera():
    rng = np.random.default_rng(1)
    centres = _floor_walk(rng, 60, 0.0, (1.0, 1.0), (19.0, 9.0))
    levels = detect_levels(centres)
    assert len(levels) == 1
    assert levels[0].index == 0
    assert len(levels[0].camera_ids) == 60
    assert np.all(levels.labels == 0)
    assert abs(levels[0].floor_y) < 0.15
    assert find_connectors(centres, levels.labels, levels) == []
    # Too few cameras to tell: still one level 0.
    few = detect_levels(centres[:5])
    assert len(few) == 1 and np.all(few.labels == 0)


def test_a_landing_is_not_a_level():
    rng = np.random.default_rng(2)
    floor = _floor_walk(rng, 40, 0.0, (1.0, 1.0), (19.0, 9.0))
    landing = _floor_walk(rng, 12, 1.6, (19.0, 9.0), (19.0, 9.0))  # half-way landing
    levels = detect_levels(np.concatenate([floor, landing]), params=LevelParams())
    assert len(levels) == 1


def test_refine_floor_finds_the_floor_layer():
    centres, order, _ = two_storeys()
    levels = detect_levels(centres, order)
    rng = np.random.default_rng(3)
    true_floor = 0.04
    floor = np.c_[rng.uniform(0, 20, 2000), rng.normal(true_floor, 0.01, 2000)]
    floor = np.c_[floor[:, 0], floor[:, 1], rng.uniform(0, 10, 2000)]
    tables = np.c_[rng.uniform(0, 20, 300), rng.normal(0.75, 0.01, 300), rng.uniform(0, 10, 300)]
    clutter = rng.uniform([0, -0.5, 0], [20, 3.0, 10], (400, 3))
    pts = np.concatenate([floor, tables, clutter])
    lv = refine_floor(levels[0], pts)
    assert lv.floor_source == "points"
    assert abs(lv.floor_y - true_floor) < 0.02
    # Too few points near the estimate: unchanged.
    assert refine_floor(levels[0], pts[:10]) == levels[0]
    both = levels.refined(pts)
    assert both[1] == levels[1]  # no points near floor 1


# ---- routing ----------------------------------------------------------------------------
FLOOR_Y = {0: 0.0, 1: STOREY_M}
STAIRS = Connector("stairs", 0, 1, STAIR_BOTTOM, STAIR_TOP, 6.8, id="s")
LIFT = Connector.lift(0, 1, (5.0, 2.0), FLOOR_Y, id="lift")


@pytest.fixture(scope="module")
def routers():
    r = Router(build_navmesh(box(0, 0, 20, 10)))
    return {0: r, 1: r, 2: r}


def test_route_up_the_stairs(routers):
    mlr = MultiLevelRouter({0: routers[0], 1: routers[1]}, [STAIRS], FLOOR_Y)
    res = mlr.route(0, [2.0, 1.5, 5.0], 1, [2.0, 4.7, 5.0])
    assert [lv for lv, _ in res.legs] == [0, 1]
    assert res.connectors_used == [STAIRS]
    legs = sum(r.length_m for _, r in res.legs)
    assert res.length_m == pytest.approx(legs + STAIRS.length_m)
    assert res.length_m == pytest.approx(16.0 + 6.8 + 10.0, abs=1e-6)
    assert not res.partial and not res.avoid_failed
    assert all(p[1] == 0.0 for p in res.legs[0][1].path)
    assert all(p[1] == STOREY_M for p in res.legs[1][1].path)
    (ins,) = res.level_changes(FLOOR_Y)
    assert ins["action"] == "stairs_up"
    assert ins["text"] == "Take the stairs up to floor 1"
    assert (ins["level"], ins["to_level"]) == (0, 1)
    assert ins["position"] == [18.0, 0.0, 5.0]
    down = level_change_instruction(STAIRS, 1, 0, FLOOR_Y)
    assert down["action"] == "stairs_down"
    assert down["text"] == "Take the stairs down to floor 0"
    assert down["position"] == [12.0, STOREY_M, 5.0]
    js = res.to_json()
    assert js["connectors"][0]["kind"] == "stairs" and len(js["legs"]) == 2


def test_same_level_uses_that_levels_router(routers):
    mlr = MultiLevelRouter(routers, [STAIRS], FLOOR_Y)
    res = mlr.route(1, [1.0, 1.0], 1, [19.0, 9.0])
    assert res.connectors_used == [] and len(res.legs) == 1
    assert res.length_m == pytest.approx(routers[1].route([1.0, 1.0], [19.0, 9.0]).length_m)
    assert res.path[0][1] == STOREY_M


def test_stairs_preferred_but_avoidable_with_a_lift(routers):
    mlr = MultiLevelRouter(routers, [STAIRS, LIFT], FLOOR_Y)
    best = mlr.route(0, [2.0, 5.0], 1, [2.0, 5.0])
    assert best.connectors_used == [STAIRS]
    res = mlr.route(0, [2.0, 5.0], 1, [2.0, 5.0], avoid={"stairs"})
    assert res.connectors_used == [LIFT]
    assert LIFT.length_m == pytest.approx(STOREY_M + LIFT_WAIT_EQUIV_M)
    assert res.length_m > best.length_m
    assert res.length_m == pytest.approx(2 * math.hypot(3, 3) + LIFT.length_m)
    assert not res.avoid_failed
    (ins,) = res.level_changes(FLOOR_Y)
    assert ins["action"] == "lift" and ins["text"] == "Take the lift to floor 1"


def test_avoid_stairs_without_lift_reports_avoid_failed(routers):
    mlr = MultiLevelRouter(routers, [STAIRS], FLOOR_Y)
    res = mlr.route(0, [2.0, 5.0], 1, [2.0, 5.0], avoid={"stairs"})
    assert res.avoid_failed
    assert res.reason == "no route avoids the stairs"
    assert res.connectors_used == [STAIRS]


def test_unreachable_level_raises(routers):
    mlr = MultiLevelRouter(routers, [STAIRS], {**FLOOR_Y, 2: 2 * STOREY_M})
    with pytest.raises(RouteError):
        mlr.route(0, [2.0, 5.0], 2, [2.0, 5.0])
    with pytest.raises(RouteError):
        mlr.route(0, [2.0, 5.0], 7, [2.0, 5.0])  # no such level
    with pytest.raises(RouteError):
        mlr.route(0, [50.0, 5.0], 1, [2.0, 5.0])  # start far off the floor


def test_two_connectors_in_a_row(routers):
    up2 = Connector("stairs", 1, 2, (3.0, 8.0), (6.0, 8.0), 5.0, id="s2")
    mlr = MultiLevelRouter(routers, [STAIRS, up2], {**FLOOR_Y, 2: 2 * STOREY_M})
    res = mlr.route(0, [2.0, 5.0], 2, [6.0, 2.0])
    assert [c.id for c in res.connectors_used] == ["s", "s2"]
    assert [lv for lv, _ in res.legs] == [0, 1, 2]
    assert res.length_m == pytest.approx(sum(r.length_m for _, r in res.legs) + 6.8 + 5.0)


def test_connector_json_round_trip_and_validation():
    for c in (STAIRS, LIFT):
        assert Connector.from_json(c.to_json()) == c
    lift = Connector.from_json(
        {"kind": "lift", "levels": [0, 1], "feet": [[5, 0, 2], [5, 3.2, 2]]}, FLOOR_Y
    )
    assert lift.foot_a == (5.0, 2.0) and lift.length_m == pytest.approx(LIFT.length_m)
    with pytest.raises(ValueError):
        Connector.from_json({"kind": "escalator", "levels": [0, 1], "feet": [[0, 0], [1, 1]]})
    with pytest.raises(ValueError):
        Connector.from_json({"kind": "lift", "levels": [0, 1], "feet": [[0, 0], [1, 1]]})
    with pytest.raises(ValueError):
        Connector.from_json({"kind": "stairs", "levels": [1, 1], "feet": [[0, 0], [1, 1]]})
