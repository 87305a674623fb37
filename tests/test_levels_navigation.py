"""A map of two floors, end to end on the navigation side (issue 19): the levels found from
the camera heights, a floor plan and mesh per level, the stairs found from the photos'
track, and routes across floors with the instruction to change floor; an accessible route
by a lift an operator set, and an honest answer when only stairs connect. The cloud is
sampled from two rooms' true geometry, one above the other (no rendering)."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import Point, box, shape

from pipeline.navigation.build import build_navigation
from pipeline.navigation.meshfile import LEVELS, level_navmesh
from pipeline.navigation.service import Navigation
from pipeline.navigation.synthetic import sample_boxes

STOREY = 3.4  # floor to floor (m): a 3 m room and its 0.4 m slab
W, D, H = 10.0, 7.0, 3.0


def _room(y0: float, furniture: list[dict]) -> list[dict]:
    walls = [
        {"label": "floor", "kind": "floor", "min": [0, y0 - 0.1, 0], "max": [W, y0, D]},
        {"label": "ceiling", "kind": "ceiling", "min": [0, y0 + H, 0], "max": [W, y0 + H + 0.1, D]},
        {"label": "wall_w", "kind": "wall", "min": [-0.1, y0, 0], "max": [0, y0 + H, D]},
        {"label": "wall_e", "kind": "wall", "min": [W, y0, 0], "max": [W + 0.1, y0 + H, D]},
        {"label": "wall_s", "kind": "wall", "min": [0, y0, -0.1], "max": [W, y0 + H, 0]},
        {"label": "wall_n", "kind": "wall", "min": [0, y0, D], "max": [W, y0 + H, D + 0.1]},
    ]
    return walls + furniture


SHELF = box(3.0, 2.0, 3.5, 5.0)  # on floor 0
TABLE = box(6.0, 3.0, 7.4, 4.0)  # on floor 1
STAIR_FOOT, STAIR_TOP = (8.8, 1.0), (8.8, 5.8)  # a straight run along the east wall


def _cloud() -> tuple[np.ndarray, np.ndarray]:
    shelf = {"label": "shelf", "kind": "shelf", "min": [3.0, 0, 2.0], "max": [3.5, 2.0, 5.0]}
    table = {"label": "table", "kind": "table",
             "min": [6.0, STOREY, 3.0], "max": [7.4, STOREY + 0.75, 4.0]}  # fmt: skip
    pts = [sample_boxes(_room(0.0, [shelf]), 40_000, 0.01, 0.0, seed=1),
           sample_boxes(_room(STOREY, [table]), 40_000, 0.01, 0.0, seed=2)]  # fmt: skip
    rng = np.random.default_rng(0)
    cams = []
    for y0 in (0.0, STOREY):  # a loop on each floor, then the stairs between them
        for a in np.linspace(0, 2 * np.pi, 40, endpoint=False):
            cams.append(
                [5 + 3.5 * np.cos(a), y0 + 1.5 + rng.normal(0, 0.08), 3.5 + 2.2 * np.sin(a)]
            )
        if y0 == 0.0:
            for s in np.linspace(0, 1, 12):
                z = STAIR_FOOT[1] + s * (STAIR_TOP[1] - STAIR_FOOT[1])
                cams.append([STAIR_FOOT[0], 1.5 + s * STOREY, z])
    return np.vstack(pts), np.array(cams)


@pytest.fixture(scope="module")
def two_floors(tmp_path_factory):
    out = tmp_path_factory.mktemp("two-floors")
    points, cams = _cloud()
    report = build_navigation(out, points=points, camera_centers=cams)
    return out, report


def test_the_floors_and_the_stairs_are_found(two_floors):
    out, report = two_floors
    doc = json.loads((out / LEVELS).read_text())
    floors = [lv["floor_y"] for lv in doc["levels"]]
    assert [lv["level"] for lv in doc["levels"]] == [0, 1]
    assert floors == pytest.approx([0.0, STOREY], abs=0.05)
    for lv in doc["levels"]:
        assert (out / level_navmesh(lv["level"])).is_file()
    (stairs,) = doc["connectors"]
    assert stairs["kind"] == "stairs" and stairs["levels"] == [0, 1]
    assert report["connectors"] == doc["connectors"]
    # Each level's plan: its own furniture, and its features say which level.
    plan = json.loads((out / "nav" / "floorplan.geojson").read_text())
    by_level = {0: [], 1: []}
    for f in plan["features"]:
        by_level[f["properties"]["level"]].append(f)
    for level, thing in ((0, SHELF), (1, TABLE)):
        walk = [
            shape(f["geometry"]) for f in by_level[level] if f["properties"]["kind"] == "walkable"
        ]
        (walkable,) = walk
        assert walkable.intersection(thing).area < 0.1 * thing.area, level
        other = TABLE if thing is SHELF else SHELF
        assert walkable.intersection(other).area > 0.9 * other.area, level  # not on this floor
        # Halfway up the stairs: the flight below, the stairwell above, no floor on either.
        assert not walkable.intersects(Point(STAIR_FOOT[0], 3.4).buffer(0.3)), level


def test_a_route_up_the_stairs_says_so(two_floors):
    out, _ = two_floors
    nav = Navigation.load(out, version="0001")
    assert nav.levels == [0, 1]
    start, goal = [1.0, 0.0, 1.0], [2.0, STOREY, 6.0]
    assert nav.level_at(start) == 0 and nav.level_at(goal) == 1
    assert nav.level_at([1.0, 1.5, 1.0]) == 0 and nav.level_at([1.0, STOREY + 1.5, 1.0]) == 1
    r = nav.route(start, goal)
    ans = nav.route_answer(r)
    acts = [i["action"] for i in ans["instructions"]]
    assert "stairs_up" in acts and acts[-1] == "arrive"
    up = ans["instructions"][acts.index("stairs_up")]
    assert up["text"] == "Take the stairs up to floor 1" and up["level"] == 0
    after = ans["instructions"][acts.index("stairs_up") + 1 :]
    assert after and all(i["level"] == 1 for i in after)
    assert all(i["position"][1] == pytest.approx(STOREY, abs=0.05) for i in after)
    ys = {round(p[1], 1) for p in ans["path"]}
    assert ys == {0.0, round(nav.floor_y[1], 1)}
    # The length: the walk on each floor plus the stairs, more than the plan distance.
    legs = sum(nav.floors[lv].router.route(*ends).length_m for lv, ends in (
        (0, (start, r.legs[0][1][-1])), (1, (r.legs[1][1][0], goal))))  # fmt: skip
    stairs = nav.connectors[0].length_m
    assert ans["length_m"] == pytest.approx(legs + stairs, abs=0.02)
    assert ans["length_m"] > np.hypot(goal[0] - start[0], goal[2] - start[2])
    # The mesh export: one object a floor, at its height.
    obj = nav.export("navmesh.obj", out / "mesh.obj").read_text()
    assert obj.count("\no level_") == 2
    ys = {round(float(v.split()[2]), 1) for v in obj.splitlines() if v.startswith("v ")}
    assert ys == {0.0, round(nav.floor_y[1], 1)}
    # Pictures: a top view of each floor with its leg.
    for level in (0, 1):
        png = nav.minimap(r, level=level)
        assert Image.open(io.BytesIO(png)).format == "PNG"
    with pytest.raises(KeyError):
        nav.minimap(r, level=2)
    # Down again.
    back = nav.route_answer(nav.route(goal, start))
    assert "stairs_down" in [i["action"] for i in back["instructions"]]


def test_an_accessible_route_takes_the_lift_or_says_it_cannot(two_floors, tmp_path):
    out, _ = two_floors
    nav = Navigation.load(out, version="0001")
    start, goal = [1.0, 0.0, 1.0], [2.0, STOREY, 6.0]
    # Only stairs connect the floors: the route uses them and says no route avoids them.
    ans = nav.route_answer(nav.route(start, goal, avoid=["stairs"]))
    assert ans["avoid_failed"] is True and "stairs" in ans["reason"]
    assert "stairs_up" in [i["action"] for i in ans["instructions"]]
    # An operator sets a lift in the south-west corner (nav/levels.json's connectors), in
    # a copy: the other tests keep the map as it was built.
    shutil.copytree(out / "nav", tmp_path / "nav")
    out = tmp_path
    doc = json.loads((out / LEVELS).read_text())
    lift = {"kind": "lift", "levels": [0, 1], "feet": [[1.0, 6.0], [1.0, 6.0]], "length_m": 33.4}
    doc["connectors"].append(lift)
    (out / LEVELS).write_text(json.dumps(doc))
    nav = Navigation.load(out, version="0002")
    plain = nav.route_answer(nav.route(start, goal))
    assert "stairs_up" in [i["action"] for i in plain["instructions"]]  # shorter than the lift
    acc = nav.route_answer(nav.route(start, goal, avoid=["stairs"]))
    acts = [i["action"] for i in acc["instructions"]]
    assert "lift" in acts and "stairs_up" not in acts and not acc.get("avoid_failed")
    step = acc["instructions"][acts.index("lift")]
    assert step["text"] == "Take the lift to floor 1"
    assert Point(step["position"][0], step["position"][2]).distance(Point(1.0, 6.0)) < 0.5
    assert acc["length_m"] > plain["length_m"]


@pytest.mark.slow
def test_the_route_service_answers_across_floors(two_floors, svc_stack, svc_built_map, tmp_path):
    """Over HTTP: the small map's bundle published as map "floors" with this two-floor
    navigation in place of its own; a route up the stairs gives one minimap per floor."""
    import httpx

    from contracts import mapstore

    store = svc_stack.store()
    bundle = tmp_path / "bundle"
    mapstore.fetch(store, svc_built_map["map_id"], None, bundle)
    shutil.rmtree(bundle / "nav")
    shutil.copytree(two_floors[0] / "nav", bundle / "nav")
    mapstore.publish(store, "floors", bundle)
    body = {"from": {"position": [1.0, 0.0, 1.0]}, "to": {"position": [2.0, STOREY, 6.0]}}
    with httpx.Client(base_url=svc_stack.base_url, timeout=120,
                      headers=svc_stack.operator_headers) as api:  # fmt: skip
        r = api.post("/v1/maps/floors/route", json=body)
        assert r.status_code == 200, r.text
        ans = r.json()
        assert [i["level"] for i in ans["instructions"]] == [0, 0, 1, 1]
        assert ans["instructions"][1]["action"] == "stairs_up"
        assert [m["level"] for m in ans["minimap_urls"]] == [0, 1]
        for m in ans["minimap_urls"]:
            png = api.get(m["url"])
            assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert api.get(ans["minimap_url"] + "?level=7").status_code == 404
        acc = api.post("/v1/maps/floors/route", json={**body, "avoid": ["stairs"]}).json()
        assert acc["avoid_failed"] is True and acc["reason"] == "no route avoids the stairs"
        assert acc["minimap_url"] != ans["minimap_url"]  # the id says what was avoided
        # An operator sets the lift; the stairs found from the photos are listed beside it.
        lift = {"id": "lift-sw", "kind": "lift", "levels": [0, 1], "feet": [[1.0, 6.0], [1.0, 6.0]]}
        assert httpx.post(f"{svc_stack.base_url}/v1/maps/floors/connectors", json=lift,
                          timeout=30).status_code == 401  # fmt: skip
        bad = {**lift, "levels": [1, 1]}
        assert api.post("/v1/maps/floors/connectors", json=bad).status_code == 422
        r = api.post("/v1/maps/floors/connectors", json=lift)
        assert r.status_code == 201 and r.json()["source"] == "operator", r.text
        listed = {c["id"]: c for c in api.get("/v1/maps/floors/connectors").json()["connectors"]}
        assert listed["lift-sw"]["kind"] == "lift"
        assert [c["source"] for c in listed.values() if c["kind"] == "stairs"] == ["track"]
        acc = api.post("/v1/maps/floors/route", json={**body, "avoid": ["stairs"]}).json()
        acts = [i["action"] for i in acc["instructions"]]
        assert "lift" in acts and "stairs_up" not in acts and "avoid_failed" not in acc, acts
        png = api.get(acc["minimap_urls"][1]["url"])  # drawn with the lift, again
        assert png.status_code == 200
        assert api.delete("/v1/maps/floors/connectors/lift-sw").status_code == 204
        assert api.delete("/v1/maps/floors/connectors/lift-sw").status_code == 404
        again = api.post("/v1/maps/floors/route", json={**body, "avoid": ["stairs"]}).json()
        assert again["avoid_failed"] is True


def test_two_flights_of_stairs_are_two_obstacles_on_each_floor(monkeypatch, tmp_path):
    """Where the stairs run is no floor (build.stairwells); two flights make two pieces,
    each its own obstacle (a MultiPolygon is no obstacle outline the OBJ export can
    extrude)."""
    from pipeline.navigation import build as nav_build
    from pipeline.navigation.levels import Connector

    found = nav_build.find_connectors

    def with_a_second_flight(*args, **kwargs):
        first = found(*args, **kwargs)[0]
        second = Connector("stairs", 0, 1, (1.5, 1.0), (1.5, 5.8), first.length_m,
                           id="stairs-west", track=((1.5, 1.0), (1.5, 5.8)))  # fmt: skip
        return [first, second]

    monkeypatch.setattr(nav_build, "find_connectors", with_a_second_flight)
    points, cams = _cloud()
    report = build_navigation(tmp_path, points=points, camera_centers=cams)
    assert len(report["connectors"]) == 2
    plan = json.loads((tmp_path / "nav" / "floorplan.geojson").read_text())
    for level in (0, 1):
        bands = [shape(f["geometry"]) for f in plan["features"]
                 if f["properties"]["kind"] == "obstacle" and f["properties"]["level"] == level
                 and f["properties"]["height_m"] == 0.0]  # fmt: skip
        assert len(bands) == 2 and all(b.geom_type == "Polygon" for b in bands), level
    assert (tmp_path / "nav" / "obstacles.obj").read_text().count("\no ") >= 4
