"""Reading maps for the services: versions and statistics from the store, POIs, exports,
and the operator's top view. Everything here reads what pipeline/ wrote; nothing rebuilds.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

from fastapi import HTTPException

from contracts import mapstore
from contracts.schemas import ConnectorCreate, ConnectorPublic, PoiCreate, PoiPublic
from contracts.storage import NotFound, ObjectStore
from services.common import MapVersions, NotAvailable, mapbundle_module


def map_ids(store: ObjectStore) -> list[str]:
    return mapstore.map_ids(store)


def current_version(store: ObjectStore, map_id: str) -> str | None:
    return mapstore.current(store, map_id)


def version_ids(store: ObjectStore, map_id: str) -> list[str]:
    return mapstore.versions(store, map_id)


def summary(store: ObjectStore, map_id: str, version: str) -> dict[str, Any]:
    try:
        return json.loads(mapstore.version_file(store, map_id, version, mapbundle_module().STATS))
    except NotFound:
        return {}


# (map, version, the manifest's creation time) -> what it changed: versions never change,
# and the creation time tells a map deleted and built again under its id apart.
_changes: dict[tuple[str, str, str], dict[str, Any]] = {}
_changes_lock = threading.Lock()
_CHANGES_KEPT = 256


def version_changes(store: ObjectStore, map_id: str, version: str) -> dict[str, Any]:
    """What `version` added and retired against the version it came from
    (pipeline/changes.py), with the obstacles' geometries; NotFound when it is not a
    complete version."""
    from pipeline.changes import version_changes as diff
    from pipeline.navigation.meshfile import FLOORPLAN

    mb = mapbundle_module()
    manifest = json.loads(mapstore.version_file(store, map_id, version, mb.MANIFEST))
    key = (map_id, version, str(manifest.get("created_utc")))
    with _changes_lock:
        if key in _changes:
            return _changes[key]
    parent = mapstore.parent(store, map_id, version)

    def read(v: str | None, name: str) -> Any:
        if v is None:
            return None
        try:
            return json.loads(mapstore.version_file(store, map_id, v, name))
        except (NotFound, ValueError):
            return None

    out = {
        "version": version,
        "parent": parent,
        **diff(read(parent, mb.PHOTOS), read(version, mb.PHOTOS) or [],
               read(parent, FLOORPLAN), read(version, FLOORPLAN), geometry=True),
    }  # fmt: skip
    with _changes_lock:
        if len(_changes) >= _CHANGES_KEPT:
            _changes.pop(next(iter(_changes)))
        _changes[key] = out
    return out


def photo_keys(store: ObjectStore, map_id: str) -> list[str]:
    return mapstore.photo_keys(store, map_id)


# --- POIs ------------------------------------------------------------------------------


def operator_pois(store: ObjectStore, map_id: str) -> list[PoiPublic]:
    # Beside the versions, not in one: an operator's POIs survive rebuilds.
    return [PoiPublic(**p, source="operator") for p in mapstore.read_pois(store, map_id)]


def put_operator_poi(store: ObjectStore, map_id: str, poi: PoiCreate) -> PoiPublic:
    """Add or replace one POI; two replicas adding POIs at once both keep theirs."""
    new = poi.model_dump(mode="json")

    def change(pois: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [p for p in pois if p.get("id") != poi.id] + [new]

    mapstore.update_pois(store, map_id, change)
    return PoiPublic(**poi.model_dump(), source="operator")


def map_pois(versions: MapVersions, map_id: str) -> list[PoiPublic]:
    """POIs the navigation build derived for the current version (none if it has none)."""
    version = versions.current(map_id)
    if version is None:
        return []
    nav = navigation_of(versions, map_id)
    return [
        PoiPublic(id=p["id"], name=p.get("name", p["id"]), position=p["position"], source="map")
        for p in nav.pois()
    ]


def pois(store: ObjectStore, versions: MapVersions, map_id: str) -> list[PoiPublic]:
    """Operator POIs override map POIs of the same id."""
    try:
        derived = map_pois(versions, map_id)
    except NotAvailable:
        derived = []
    merged = {p.id: p for p in derived}
    merged.update({p.id: p for p in operator_pois(store, map_id)})
    return list(merged.values())


def find_poi(store: ObjectStore, versions: MapVersions, map_id: str, poi_id: str) -> PoiPublic:
    for p in pois(store, versions, map_id):
        if p.id == poi_id:
            return p
    raise HTTPException(status_code=404, detail=f"map {map_id!r} has no POI {poi_id!r}")


# --- connectors between floors ---------------------------------------------------------


def operator_connectors(store: ObjectStore, map_id: str) -> list[ConnectorPublic]:
    # Beside the versions, as POIs: an operator's lift survives rebuilds.
    return [ConnectorPublic(**c, source="operator")
            for c in mapstore.read_connectors(store, map_id)]  # fmt: skip


def put_operator_connector(store: ObjectStore, map_id: str, c: ConnectorCreate) -> ConnectorPublic:
    """Add or replace one connector (by id); concurrent writers keep each other's."""
    new = c.model_dump(mode="json")

    def change(items: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [x for x in items if x.get("id") != c.id] + [new]

    mapstore.update_connectors(store, map_id, change)
    return ConnectorPublic(**new, source="operator")


def delete_operator_connector(store: ObjectStore, map_id: str, connector_id: str) -> bool:
    gone = []

    def change(items: list[dict[str, Any]]) -> list[dict[str, Any]]:
        gone[:] = [x for x in items if x.get("id") == connector_id]
        return [x for x in items if x.get("id") != connector_id]

    mapstore.update_connectors(store, map_id, change)
    return bool(gone)


def connectors(store: ObjectStore, versions: MapVersions, map_id: str) -> list[ConnectorPublic]:
    """The current version's connectors found from its photos, then the operators' (one
    with a found one's id replaces it)."""
    found: list[ConnectorPublic] = []
    if versions.current(map_id) is not None:
        try:
            nav = navigation_of(versions, map_id)
            found = [ConnectorPublic(**c.to_json()) for c in nav.connectors]
        except NotAvailable:
            pass
    merged = {c.id: c for c in found}
    merged.update({c.id: c for c in operator_connectors(store, map_id)})
    return list(merged.values())


# --- navigation and exports ------------------------------------------------------------


class _OneAtATime:
    """A loaded Navigation used by one request thread at a time. Its geometry tests run
    on shapely's prepared geometries, whose GEOS indices are not safe to query from two
    threads at once: concurrent routes crashed the process (SIGSEGV in
    PreparedPolygon::covers) under the reliability benchmark's load."""

    def __init__(self, nav: Any):
        self._nav = nav
        self._lock = threading.RLock()

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._nav, name)
        if not callable(attr):
            return attr

        def locked(*args: Any, **kwargs: Any) -> Any:
            with self._lock:
                return attr(*args, **kwargs)

        return locked


def navigation_of(versions: MapVersions, map_id: str):
    """The current version's navigation (query side), loaded once per version."""
    try:
        from pipeline.navigation.service import Navigation, NavigationMissing
    except ImportError as exc:
        raise NotAvailable("navigation", str(exc)) from None

    def load(bundle: Path, version: str):
        try:
            return _OneAtATime(Navigation.load(bundle, version=version))
        except NavigationMissing as exc:
            raise NotAvailable(
                f"navigation of map {map_id!r} version {version}", str(exc)
            ) from None

    return versions.loaded(map_id, "navigation", load)[1]


def export_file(versions: MapVersions, map_id: str, name: str) -> tuple[str, Path]:
    """(version, local file) of an export of the current version, made once per version."""
    version = versions.require_current(map_id)
    bundle = versions.bundle_dir(map_id, version)
    out = bundle.parent / f"{version}.exports" / name
    if out.exists():
        return version, out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".part")
    if name == "cloud.ply":
        import pycolmap

        mb = mapbundle_module()
        pycolmap.Reconstruction(bundle / mb.MODEL_DIR).export_PLY(str(tmp))
    else:
        nav = navigation_of(versions, map_id)
        nav.export(name, tmp)
    tmp.replace(out)
    return version, out


# --- top view --------------------------------------------------------------------------


def top_view(versions: MapVersions, map_id: str) -> dict[str, Any]:
    """The dashboard's top view of the current version (cached per version)."""

    def load(bundle: Path, version: str) -> dict[str, Any]:
        import numpy as np
        import pycolmap

        from pipeline.qa import top_view as qa_top_view

        mb = mapbundle_module()
        rec = pycolmap.Reconstruction(bundle / mb.MODEL_DIR)
        pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
        names, centres, dirs = [], [], []
        for img in rec.images.values():
            if not img.has_pose:
                continue
            pose = img.cam_from_world()
            R = pose.rotation.matrix()
            names.append(img.name)
            centres.append(img.projection_center())
            dirs.append(R[2, :])  # the camera's +z axis (forward) in world coordinates
        tv = qa_top_view(pts, np.array(centres), np.array(dirs), names)
        stats = json.loads((bundle / mb.STATS).read_text()) if (bundle / mb.STATS).exists() else {}
        tv["metric"] = stats.get("metric")
        tv["map_version"] = version
        tv.update(_floorplan_outlines(versions, map_id))
        return tv

    return versions.loaded(map_id, "topview", load)[1]


def _floorplan_outlines(versions: MapVersions, map_id: str) -> dict[str, Any]:
    """The floor plan for the top view: `obstacles` and `boundary` (their outer rings),
    `unknown` (every ring, outer and holes, of the area no camera saw, to be filled
    even-odd) as lists of [x, z] rings, and `unknown_m2` (0 for plans without it)."""
    try:
        nav = navigation_of(versions, map_id)
    except NotAvailable:
        return {"obstacles": [], "boundary": [], "unknown": [], "unknown_m2": 0.0}
    gj = nav.floorplan_geojson()
    obstacles, boundary, unknown = [], [], []
    for f in gj.get("features", []):
        kind = (f.get("properties") or {}).get("kind")
        geom = f.get("geometry") or {}
        polys = []
        if geom.get("type") == "Polygon":
            polys = [geom["coordinates"]]
        elif geom.get("type") == "MultiPolygon":
            polys = geom["coordinates"]
        polys = [p for p in polys if p]  # an empty Polygon has no rings
        if kind == "obstacle":
            obstacles.extend(p[0] for p in polys)
        elif kind == "boundary":
            boundary.extend(p[0] for p in polys)
        elif kind == "unknown":
            unknown.extend(ring for p in polys for ring in p)
    return {"obstacles": obstacles, "boundary": boundary, "unknown": unknown,
            "unknown_m2": round(float(nav.unknown.area), 2)}  # fmt: skip
