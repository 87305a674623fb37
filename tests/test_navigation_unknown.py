"""The floor plan's third area kind, `unknown` (never seen by a camera: not walkable), on
the query side: loading it, drawing it on the minimap, and routes that it does not change.

The bundle is written the way the floor-plan builder writes one (walkable = room minus
obstacles minus the unknown area; the mesh built from that walkable area by the real mesh
builder), then read back through `Navigation.load`; plans written before the kind existed
(no unknown feature) must keep working. No rendered scene is needed.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box, mapping

from pipeline.navigation.meshfile import (
    FLOORPLAN,
    NAVMESH,
    POIS,
    load_floorplan_geojson,
    load_unknown,
    save_navmesh,
)
from pipeline.navigation.minimap import (
    FREE,
    OUTSIDE,
    UNKNOWN,
    UNKNOWN_HATCH,
    render_minimap,
)
from pipeline.navigation.navmesh import build_navmesh
from pipeline.navigation.pois import save_pois
from pipeline.navigation.service import Navigation

ARTIFACTS = Path(__file__).parent / "artifacts"
ROOM = box(0, 0, 8, 6)
SHELF = box(3, 2, 4, 5)
# Two corners no camera saw: behind the shelf's end, and by the far wall.
UNKNOWN_AREA = MultiPolygon([box(6, 4, 8, 6), box(0, 4.5, 1.2, 6)])
START, GOAL = (5.0, 5.5), (7.5, 3.5)  # the straight line between them crosses the unknown corner


def _feature(kind: str, geom, **props) -> dict:
    return {"type": "Feature", "properties": {"kind": kind, **props}, "geometry": mapping(geom)}


def _floorplan(unknown=UNKNOWN_AREA) -> dict:
    walkable = ROOM.difference(SHELF).difference(UNKNOWN_AREA)
    feats = [
        _feature("boundary", ROOM),
        _feature("obstacle", SHELF, id=0, height_m=1.8, n_points=400),
        _feature("walkable", walkable, area_m2=round(walkable.area, 3)),
    ]
    if unknown is not None:
        feats.append(_feature("unknown", unknown, area_m2=round(unknown.area, 3)))
    return {
        "type": "FeatureCollection",
        "properties": {"schema": "indoornav-floorplan/1"},
        "features": feats,
    }


def _bundle(root: Path, floorplan: dict) -> Path:
    """A bundle's nav/ as the build writes it: the mesh from the plan's walkable area."""
    _, _, walkable = load_floorplan_geojson(floorplan)
    save_navmesh(build_navmesh(walkable), root / NAVMESH)
    (root / FLOORPLAN).write_text(json.dumps(floorplan))
    save_pois([{"id": "desk", "name": "Desk", "position": [GOAL[0], 0.0, GOAL[1]]}], root / POIS)
    return root


@pytest.fixture(scope="module")
def bundles(tmp_path_factory) -> dict[str, Path]:
    """The same room twice: with the unknown feature, and as an older plan without it."""
    d = tmp_path_factory.mktemp("unknown")
    return {
        "new": _bundle(d / "new", _floorplan()),
        "old": _bundle(d / "old", _floorplan(unknown=None)),
    }


def _to_px(xz, bounds, scale: float = 32.0, margin_m: float = 0.6) -> tuple[int, int]:
    """minimap.py's plan -> pixel mapping (the defaults: 32 px/m, 0.6 m margin)."""
    minx, minz = bounds[0], bounds[1]
    return int((xz[0] - minx + margin_m) * scale), int((xz[1] - minz + margin_m) * scale)


def _inner_grid(area, inset_m: float = 0.15, step_m: float = 0.1) -> list[tuple[float, float]]:
    inner = area.buffer(-inset_m)
    x0, z0, x1, z1 = inner.bounds
    return [(x, z) for x in np.arange(x0, x1, step_m) for z in np.arange(z0, z1, step_m)
            if inner.contains(Point(x, z))]  # fmt: skip


def test_load_unknown_reads_the_feature_and_is_empty_without_it():
    fp = _floorplan()
    got = load_unknown(fp)
    assert got.geom_type == "MultiPolygon"
    assert got.symmetric_difference(UNKNOWN_AREA).area < 1e-9
    # The three values callers unpack are unchanged by the new feature.
    boundary, obstacles, walkable = load_floorplan_geojson(fp)
    assert boundary.equals(ROOM) and len(obstacles) == 1
    assert walkable.intersection(UNKNOWN_AREA).area < 1e-9
    # Old plans (no feature) and an empty one (a room seen everywhere): an empty Polygon.
    for plan in (_floorplan(unknown=None), _floorplan(unknown=Polygon())):
        empty = load_unknown(plan)
        assert isinstance(empty, Polygon) and empty.is_empty
    # One Polygon feature comes back as that Polygon; a path to a file works too.
    one = load_unknown(_floorplan(unknown=box(6, 4, 8, 6)))
    assert one.geom_type == "Polygon" and one.area == pytest.approx(4.0)


def test_old_floorplan_without_unknown_still_loads_and_routes(bundles):
    nav = Navigation.load(bundles["old"], version="0001")
    assert nav.unknown.is_empty
    r = nav.route([START[0], 0.0, START[1]], "desk", heading_deg=180.0)
    assert nav.route_answer(r)["instructions"][-1]["action"] == "arrive"
    png = Image.open(io.BytesIO(nav.minimap(r)))
    # No legend strip: the picture is the plan alone, as before the kind existed.
    b = nav.boundary.bounds
    assert png.size == (
        int(np.ceil((b[2] - b[0] + 1.2) * 32)),
        int(np.ceil((b[3] - b[1] + 1.2) * 32)),
    )
    assert nav.minimap(r) == render_minimap(
        nav.boundary, nav.walkable, [o for o, _ in nav.obstacles], r.plan, 180.0, r.plan[1:-1]
    )


def test_minimap_draws_the_unknown_area_and_the_route_avoids_it(bundles):
    new = Navigation.load(bundles["new"], version="0001")
    old = Navigation.load(bundles["old"], version="0001")
    assert new.unknown.symmetric_difference(UNKNOWN_AREA).area < 1e-9

    # The route: the same with or without the feature, and it never enters the area (the
    # walkable area, and so the mesh, left it out), though the straight line crosses it.
    start = [START[0], 0.0, START[1]]
    r_new = new.route(start, "desk", heading_deg=180.0)
    r_old = old.route(start, "desk", heading_deg=180.0)
    assert new.route_answer(r_new) == old.route_answer(r_old)
    assert LineString([START, GOAL]).intersection(UNKNOWN_AREA).length > 0.5
    path = LineString(r_new.plan)
    # An agent radius away, less the mesh's 1 cm outline simplification.
    assert path.distance(UNKNOWN_AREA) >= new.router.mesh.agent_radius_m - 0.011
    assert path.length > LineString([START, GOAL]).length + 0.05

    png_bytes = new.minimap(r_new)
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "minimap_unknown.png").write_bytes(png_bytes)
    img = np.asarray(Image.open(io.BytesIO(png_bytes)).convert("RGB"))
    old_img = np.asarray(Image.open(io.BytesIO(old.minimap(r_old))).convert("RGB"))
    b = new.boundary.bounds
    plan_h = old_img.shape[0]
    assert img.shape[1] == old_img.shape[1] and img.shape[0] > plan_h  # + the legend strip

    colours = {UNKNOWN, UNKNOWN_HATCH}
    for part in UNKNOWN_AREA.geoms:
        samples = [tuple(int(v) for v in img[z, x]) for x, z in
                   (_to_px(p, b) for p in _inner_grid(part))]  # fmt: skip
        assert len(samples) > 50
        # Every pixel well inside the area is the hatch's fill or its lines, both present.
        assert set(samples) <= colours, set(samples) - colours
        assert sum(s == UNKNOWN for s in samples) > 0.5 * len(samples)
        assert any(s == UNKNOWN_HATCH for s in samples)
        # Without the feature the same place showed as outside the plan.
        x, z = _to_px(part.representative_point().coords[0], b)
        assert tuple(old_img[z, x]) == OUTSIDE
    # Free floor and the route are drawn as before: the plans differ only in the unknown
    # area (and its outline), and the legend strip below the plan.
    differ = np.any(img[:plan_h] != old_img, axis=2)
    zs, xs = np.nonzero(differ)
    near = UNKNOWN_AREA.buffer(0.1)
    off = [(x, z) for x, z in zip(xs, zs, strict=True)
           if not near.contains(Point(x / 32 - 0.6 + b[0], z / 32 - 0.6 + b[1]))]  # fmt: skip
    assert not off, off[:10]
    x, z = _to_px((2.0, 1.0), b)
    assert tuple(img[z, x]) == FREE


def test_minimap_keeps_holes_in_the_unknown_area_open():
    """A seen island inside the never-seen area is drawn as what it is (here free floor)."""
    ring = box(5, 3, 8, 6)
    island = box(6, 4, 7, 5)
    unknown = Polygon(ring.exterior.coords, [island.exterior.coords])
    walkable = ROOM.difference(SHELF).difference(unknown)
    img = np.asarray(Image.open(io.BytesIO(render_minimap(
        ROOM, walkable, [SHELF], unknown=unknown))).convert("RGB"))  # fmt: skip
    b = ROOM.bounds
    x, z = _to_px((6.5, 4.5), b)
    assert tuple(img[z, x]) == FREE
    x, z = _to_px((5.5, 3.5), b)
    assert tuple(img[z, x]) in {UNKNOWN, UNKNOWN_HATCH}
    # An unseen patch inside that island is unknown again, whatever order the parts have.
    patch = box(6.3, 4.3, 6.7, 4.7)
    for parts in ([unknown, patch], [patch, unknown]):
        img = np.asarray(Image.open(io.BytesIO(render_minimap(
            ROOM, walkable, [SHELF], unknown=MultiPolygon(parts)))).convert("RGB"))  # fmt: skip
        assert tuple(img[_to_px((6.5, 4.5), b)[::-1]]) in {UNKNOWN, UNKNOWN_HATCH}
        assert tuple(img[_to_px((6.15, 4.5), b)[::-1]]) == FREE
    # None or empty: no legend strip, the same picture as without the argument.
    plain = render_minimap(ROOM, walkable, [SHELF])
    assert render_minimap(ROOM, walkable, [SHELF], unknown=Polygon()) == plain
    assert render_minimap(ROOM, walkable, [SHELF], unknown=None) == plain
