"""What a version changed against the one it came from (pipeline/changes.py)."""

from __future__ import annotations

from shapely.geometry import box, mapping

from pipeline.changes import counts, version_changes


def _photos(registered: list[str], other: list[str] = ()) -> list[dict]:
    return [{"name": n, "state": "registered"} for n in registered] + [
        {"name": n, "state": "unregistered"} for n in other
    ]


def _plan(*obstacles) -> dict:
    feats = [{"type": "Feature", "properties": {"kind": "walkable"},
              "geometry": mapping(box(0, 0, 10, 10))}]  # fmt: skip
    feats += [
        {"type": "Feature", "properties": {"kind": "obstacle", "height_m": 0.75},
         "geometry": mapping(o)} for o in obstacles
    ]  # fmt: skip
    return {"type": "FeatureCollection", "features": feats}


def test_photos_and_obstacles_added_and_retired():
    table, shelf, moved_to = box(2, 2, 3, 3), box(6, 0, 6.5, 4), box(7, 7, 8, 8)
    old = _photos(["a", "b", "c"], ["d"])
    new = _photos(["b", "c", "d", "e"], ["a"])
    # The shelf's outline moved by 5 cm (same obstacle); the table moved across the room.
    ch = version_changes(
        old, new, _plan(table, shelf), _plan(box(6.05, 0, 6.55, 4), moved_to), geometry=True
    )
    assert ch["photos_added"] == ["d", "e"] and ch["photos_retired"] == ["a"]
    assert (ch["obstacles_added"], ch["obstacles_removed"]) == (1, 1)
    assert ch["obstacle_m2_added"] == ch["obstacle_m2_removed"] == 1.0
    assert ch["obstacles_added_geometry"][0]["type"] == "Polygon"
    assert counts(ch) == {
        "photos_added": 2, "photos_retired": 1, "obstacles_added": 1, "obstacles_removed": 1,
        "obstacle_m2_added": 1.0, "obstacle_m2_removed": 1.0,
    }  # fmt: skip


def test_the_first_version_adds_everything_and_a_version_without_a_plan_no_obstacle():
    ch = version_changes(None, _photos(["a", "b"]), None, _plan(box(1, 1, 2, 2)))
    assert ch["photos_added"] == ["a", "b"] and ch["obstacles_added"] == 1
    assert "obstacles_added_geometry" not in ch
    ch = version_changes(_photos(["a"]), _photos(["a"]), None, None)
    assert counts(ch)["photos_added"] == 0 and ch["obstacles_removed"] == 0
