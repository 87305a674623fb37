"""What a map version changed against the version it came from (docs/services.md,
"History"): the photos it added and retired, the obstacles it added and removed.

Pure: it reads two bundles' `photos.json` and `nav/floorplan.geojson` as parsed JSON, so
the API can answer from the store and a test from two directories."""

from __future__ import annotations

from typing import Any

from shapely.geometry import Polygon, mapping, shape
from shapely.ops import unary_union

# Obstacles are compared as footprints: what one version's obstacles cover and the other's
# do not, opened by SLIVER_M (floor plans of one room rebuilt from more photos move
# outlines by centimetres) and kept in pieces of MIN_CHANGE_M2 or more. Obstacles of one
# plan may overlap (a hull around a table group and a chair in it), so they are not
# matched one to one.
SLIVER_M = 0.05
MIN_CHANGE_M2 = 0.05


def registered(photos: list[dict[str, Any]] | None) -> set[str]:
    return {p["name"] for p in photos or [] if p.get("state") == "registered"}


def _footprint(floorplan: dict[str, Any] | None) -> Any:
    if not floorplan:
        return Polygon()
    return unary_union(
        [
            shape(f["geometry"])
            for f in floorplan.get("features", [])
            if f.get("properties", {}).get("kind") == "obstacle"
        ]
        or [Polygon()]
    )


def _pieces(a: Any, b: Any) -> list[Any]:
    """The parts of footprint `a` outside `b`, without slivers, largest first."""
    d = a.difference(b).buffer(-SLIVER_M, join_style="mitre").buffer(SLIVER_M, join_style="mitre")
    parts = [g for g in getattr(d, "geoms", [d]) if not g.is_empty and g.area >= MIN_CHANGE_M2]
    return sorted(parts, key=lambda g: -g.area)


def version_changes(
    old_photos: list[dict[str, Any]] | None,
    new_photos: list[dict[str, Any]],
    old_floorplan: dict[str, Any] | None,
    new_floorplan: dict[str, Any] | None,
    *,
    geometry: bool = False,
) -> dict[str, Any]:
    """The difference from the old version (None: there was none) to the new one. Photos
    by name (registered in one and not the other); obstacle footprint gained and lost, in
    pieces with their areas, and their GeoJSON geometries when `geometry`."""
    old_reg, new_reg = registered(old_photos), registered(new_photos)
    old_fp, new_fp = _footprint(old_floorplan), _footprint(new_floorplan)
    added, removed = _pieces(new_fp, old_fp), _pieces(old_fp, new_fp)
    out: dict[str, Any] = {
        "photos_added": sorted(new_reg - old_reg),
        "photos_retired": sorted(old_reg - new_reg),
        "obstacles_added": len(added),
        "obstacles_removed": len(removed),
        "obstacle_m2_added": round(sum(g.area for g in added), 3),
        "obstacle_m2_removed": round(sum(g.area for g in removed), 3),
    }
    if geometry:
        out["obstacles_added_geometry"] = [mapping(g) for g in added]
        out["obstacles_removed_geometry"] = [mapping(g) for g in removed]
    return out


def counts(changes: dict[str, Any]) -> dict[str, Any]:
    """The short form `GET /v1/maps/{map}` lists per version: the numbers, no names or
    footprints (and nothing else a caller added, such as the version ids)."""
    out = {}
    for k, v in changes.items():
        if isinstance(v, list) and not k.endswith("_geometry"):
            out[k] = len(v)
        elif isinstance(v, int | float) and not isinstance(v, bool):
            out[k] = v
    return out
