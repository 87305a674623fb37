"""Navigation build step (build side): map bundle -> `nav/` artefacts in that bundle.

    report = build_navigation(bundle_dir)                # from bundle/model (pycolmap)
    report = build_navigation(bundle_dir, points=P, camera_centers=C, views=V)  # any cloud

Writes, in `bundle_dir/nav/`:
    floorplan.geojson   boundary, obstacles (height_m), walkable, in plan coordinates [x, z]
    obstacles.obj       obstacle outlines extruded to their heights
    navmesh.npz         the navigation mesh and visibility graph (versioned, see meshfile)
    views.npz           photo poses, intrinsics and observed points for instruction photos
    pois.json           named destinations
    report.json         parameters, counts, timings
The step is idempotent: with `force=False` an existing, readable navmesh is kept.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from pipeline.navigation.floorplan import (
    GEOJSON_SCHEMA,
    FloorplanError,
    FloorplanParams,
    Obstacle,
    Rays,
    build_floorplan,
    obstacles_obj,
    write_geojson,
)
from pipeline.navigation.levels import LevelParams, Levels, detect_levels, find_connectors
from pipeline.navigation.meshfile import (
    FLOORPLAN,
    LEVELS,
    LEVELS_SCHEMA,
    NAV_DIR,
    NAV_REPORT,
    NAVMESH,
    OBSTACLES_OBJ,
    POIS,
    VIEWS,
    NavMeshFormatError,
    level_navmesh,
    load_navmesh,
    save_navmesh,
)
from pipeline.navigation.navmesh import NavMeshParams, build_navmesh
from pipeline.navigation.pois import save_pois
from pipeline.navigation.views import Views, views_from_reconstruction


@dataclass
class Observations:
    """Every map point with the rays that saw it (for free-space carving): points (N, 3),
    reprojection error (px), track length and widest triangulation angle (deg) per point;
    camera centres (M, 3); one row per observation in `obs_point` / `obs_cam`."""

    points: np.ndarray
    error_px: np.ndarray
    track: np.ndarray
    angle_deg: np.ndarray
    cameras: np.ndarray
    obs_point: np.ndarray
    obs_cam: np.ndarray
    # The photo of each camera, when known (capture order is name order).
    names: list[str] | None = None

    def subset(self, mask: np.ndarray) -> Observations:
        """The points in `mask` and their observations (cameras unchanged)."""
        remap = np.full(len(self.points), -1, np.int64)
        remap[mask] = np.arange(int(mask.sum()))
        keep = mask[self.obs_point]
        return Observations(self.points[mask], self.error_px[mask], self.track[mask],
                            self.angle_deg[mask], self.cameras, remap[self.obs_point[keep]],
                            self.obs_cam[keep], self.names)  # fmt: skip

    def of_cameras(self, cams: np.ndarray) -> Observations:
        """Only the observations of the cameras in `cams` (a mask), those cameras alone;
        points keep their track statistics (how precise they are does not change)."""
        remap = np.full(len(self.cameras), -1, np.int64)
        remap[cams] = np.arange(int(cams.sum()))
        keep = cams[self.obs_cam]
        names = (
            None if self.names is None else [n for n, c in zip(self.names, cams, strict=True) if c]
        )
        return Observations(self.points, self.error_px, self.track, self.angle_deg,
                            self.cameras[cams], self.obs_point[keep], remap[self.obs_cam[keep]],
                            names)  # fmt: skip

    def lifted(self, dy: float) -> Observations:
        """Everything moved up by `dy` metres (down for a negative one)."""
        shift = np.array([0.0, dy, 0.0])
        return dataclasses.replace(self, points=self.points + shift, cameras=self.cameras + shift)


# A level's points reach this far below its floor (m): its floor's own points, which
# scatter a few centimetres, and none of the floor below (a storey is 2.4 m or more).
LEVEL_MARGIN_M = 0.5
# A point at least this far below a level's floor that a camera of that level saw was seen
# through a hole in the floor (a stairwell's opening): the sight line crossed the floor's
# height where there is no floor (m).
OPENING_BELOW_M = 0.3
OPENING_CELL_M = 0.1  # sight lines are counted in cells this size (m)
OPENING_MIN_LINES = 2  # a cell is open where this many sight lines crossed it
OPENING_CLOSE_M = 0.3  # cells closer than this are one opening (m)
OPENING_MIN_POINTS = 10  # an opening is this many sight lines or more (a few are noise)
# Half the width of a flight of stairs (m; stairs are 0.9-1.2 m wide): about the walk up
# them, the lower floor has the stairs and the upper one the stairwell, neither floor to
# walk on.
STAIR_HALF_WIDTH_M = 0.5


@dataclass(frozen=True)
class NavigationParams:
    floorplan: FloorplanParams = field(default_factory=FloorplanParams)
    navmesh: NavMeshParams = field(default_factory=NavMeshParams)
    # Floors found from the camera heights (levels.py); a map of one floor is built as
    # before.
    find_levels: bool = True
    levels: LevelParams = field(default_factory=LevelParams)
    # Points seen by fewer photos, or farther from their features, or from rays closer
    # together, are too often wrong to shape obstacles. On full-1's reconstruction 1.7% of
    # the points seen 3+ times within 4 px lie more than 5 cm off every true surface; of
    # those within 1 px and from rays 5+ degrees apart 0.5%, and they are 87% of the cloud
    # (the rest include most table-top points, seen at grazing angles). With 4 px and no
    # angle test, walkable IoU 0.906 and the worst of 24 routes 1.120 x optimal; with
    # 1 px and 5 degrees 0.956 and 1.019. 0.75 px or 7 degrees let route r10 cross a true
    # obstacle. Tables keep a few top points (FloorplanParams.surface_min_m).
    min_track_length: int = 3
    max_reprojection_error_px: float = 1.0
    min_triangulation_deg: float = 5.0

    def precise_mask(self, obs: Observations) -> np.ndarray:
        """The points of `obs` precise enough to shape obstacles by themselves."""
        return (
            (obs.track >= self.min_track_length)
            & (obs.error_px <= self.max_reprojection_error_px)
            & (obs.angle_deg >= self.min_triangulation_deg)
        )


def observations_from_reconstruction(rec, min_track_length: int = 2) -> Observations:
    """All points seen by `min_track_length` registered photos, with their rays."""
    ids = [iid for iid, im in rec.images.items() if im.has_pose]
    cam_index = {iid: k for k, iid in enumerate(ids)}
    centers = np.array([rec.images[i].projection_center() for i in ids]).reshape(-1, 3)
    pts, err, track, ang, op, oc = [], [], [], [], [], []
    for pt in rec.points3D.values():
        cams = [cam_index[e.image_id] for e in pt.track.elements if e.image_id in cam_index]
        if len(cams) < min_track_length:
            continue
        u = pt.xyz - centers[cams]
        u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
        k = len(pts)
        pts.append(pt.xyz)
        err.append(pt.error)
        track.append(len(cams))
        ang.append(float(np.degrees(np.arccos(np.clip((u @ u.T).min(), -1.0, 1.0)))))
        op.extend([k] * len(cams))
        oc.extend(cams)
    return Observations(
        np.array(pts, float).reshape(-1, 3),
        np.array(err, float),
        np.array(track, np.int64),
        np.array(ang, float),
        centers,
        np.array(op, np.int64),
        np.array(oc, np.int64),
        [rec.images[i].name for i in ids],
    )


def build_navigation(
    bundle_dir: str | Path,
    *,
    points: np.ndarray | None = None,
    camera_centers: np.ndarray | None = None,
    views: Views | None = None,
    view_dirs: np.ndarray | None = None,
    observations: Observations | None = None,
    pois: list[dict] | None = None,
    params: NavigationParams | None = None,
    force: bool = True,
    source: str | Path | None = None,
) -> dict:
    """Build the floor plan, mesh, views and POIs of a bundle; returns the report.

    `source` is the bundle to read the model from when it is not `bundle_dir` itself (a
    published version stays untouched and its navigation goes to a cache)."""
    p = params or NavigationParams()
    root = Path(bundle_dir)
    src = Path(source) if source is not None else root
    if not force and (root / NAVMESH).is_file():
        try:
            load_navmesh(root / NAVMESH)
            return json.loads((root / NAV_REPORT).read_text())
        except (NavMeshFormatError, FileNotFoundError, json.JSONDecodeError):
            pass  # stale or broken: rebuild
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    stats_path = src / "stats.json"
    # Heights, gaps and the agent radius are in metres: a map without scale (built without
    # GCPs) gets no navigation rather than a wrong one.
    given = points is not None or observations is not None
    if (
        not given
        and stats_path.is_file()
        and not json.loads(stats_path.read_text()).get("metric", False)
    ):
        return {
            "available": False,
            "reason": "the map is not metric (no GCPs, or none that agree with it)",
        }
    if not given:
        import pycolmap

        model = src / "model"
        if not model.is_dir():
            raise FloorplanError(f"{src} has no model/ and no cloud was given")
        rec = pycolmap.Reconstruction(str(model))
        observations = observations_from_reconstruction(rec)
        if views is None:
            views = views_from_reconstruction(rec)
        timings["load_model"] = time.perf_counter() - t0
    if observations is not None:
        # Every point with its rays: free space is carved, imprecise points count where
        # the rays confirm them (FloorplanParams.evidence_max_error_px).
        points, camera_centers = observations.points, observations.cameras
    if camera_centers is None:
        raise FloorplanError("camera positions are needed with a given cloud")

    if p.find_levels:
        # A given cloud without rays: its points alone, the cameras in the order given.
        obs = observations or _points_only(points, camera_centers)
        levels = detect_levels(obs.cameras, _capture_order(obs), p.levels)
        if len(levels) > 1:
            return _build_levels(root, obs, levels.anchored(), views, pois, p,
                                 rays=observations is not None, timings=timings, t0=t0)  # fmt: skip
    t = time.perf_counter()
    if observations is not None:
        fp = build_floorplan(points, camera_centers, p.floorplan,
                             rays=Rays.of(observations), precise=p.precise_mask(observations))  # fmt: skip
    else:
        fp = build_floorplan(points, camera_centers, p.floorplan, view_dirs=view_dirs)
    timings["floorplan"] = time.perf_counter() - t
    write_geojson(fp, root / FLOORPLAN)
    (root / OBSTACLES_OBJ).write_text(
        obstacles_obj([(o.polygon, o.height_m) for o in fp.obstacles])
    )

    t = time.perf_counter()
    mesh = build_navmesh(fp.walkable, p.navmesh, meta={"source_points": int(len(points))})
    timings["navmesh"] = time.perf_counter() - t
    save_navmesh(mesh, root / NAVMESH)
    return _finish(root, p, views, pois, timings, t0, {"floorplan": fp.stats, "navmesh": mesh.meta})


def _finish(
    root: Path,
    p: NavigationParams,
    views: Views | None,
    pois: list[dict] | None,
    timings: dict[str, float],
    t0: float,
    contents: dict,
) -> dict:
    """The views and POIs saved, and the report (with `contents`: what was built) written
    and listed in the manifest; returns the report."""
    if views is not None:
        views.save(root / VIEWS)
    save_pois(pois or [], root / POIS)
    timings["total"] = time.perf_counter() - t0
    root.mkdir(parents=True, exist_ok=True)
    report = {
        "schema": "indoornav-nav-report/1",
        "available": True,
        "params": asdict(p),
        **contents,
        "views": 0 if views is None else len(views.names),
        "pois": len(pois or []),
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    (root / NAV_REPORT).write_text(json.dumps(report, indent=2))
    _add_to_manifest(root)
    return report


def _capture_order(obs: Observations) -> np.ndarray | None:
    """Camera indices in capture order (photo-name order), when the names are known."""
    return None if obs.names is None else np.argsort(np.array(obs.names), kind="stable")


def level_observations(obs: Observations, levels: Levels, k: int) -> Observations:
    """What level k's plan is built from, with its floor at y = 0: the points from half a
    metre below its floor to half a metre below the next floor up (the slab and the
    ceiling of the floor below are below it, the next floor's furniture above), seen by
    the cameras of that level only (those on the stairs and on other floors see it
    through openings and at grazing angles)."""
    lv = levels[k]
    above = [o.floor_y for o in levels if o.floor_y > lv.floor_y]
    top = min(above) - LEVEL_MARGIN_M if above else np.inf
    y = obs.points[:, 1]
    band = (y >= lv.floor_y - LEVEL_MARGIN_M) & (y < top)
    return obs.subset(band).of_cameras(levels.labels == lv.index).lifted(-lv.floor_y)


def floor_openings(obs: Observations, levels: Levels, k: int, p: NavigationParams):
    """Where level k's floor has a hole (a stairwell): the sight lines from its cameras to
    precise points more than OPENING_BELOW_M below its floor cross the floor's height
    there. Counted in OPENING_CELL_M cells, joined within OPENING_CLOSE_M; an empty Polygon
    for the lowest level or where nothing was seen through the floor."""
    lv = levels[k]
    if all(o.floor_y >= lv.floor_y for o in levels):
        return Polygon()
    mine = (levels.labels == lv.index)[obs.obs_cam]
    pt, cam = obs.obs_point[mine], obs.obs_cam[mine]
    P, C = obs.points[pt], obs.cameras[cam]
    down = (P[:, 1] < lv.floor_y - OPENING_BELOW_M) & p.precise_mask(obs)[pt]
    P, C = P[down], C[down]
    if len(P) < OPENING_MIN_POINTS:
        return Polygon()
    t = (C[:, 1] - lv.floor_y) / (C[:, 1] - P[:, 1])
    X = C[:, [0, 2]] + t[:, None] * (P[:, [0, 2]] - C[:, [0, 2]])
    cells, counts = np.unique(np.floor(X / OPENING_CELL_M).astype(np.int64), axis=0,
                              return_counts=True)  # fmt: skip
    cells = cells[counts >= OPENING_MIN_LINES]
    if len(cells) == 0:
        return Polygon()
    boxes = shapely.box(*(cells * OPENING_CELL_M).T, *((cells + 1) * OPENING_CELL_M).T)
    half = OPENING_CLOSE_M / 2
    joined = (
        shapely.union_all(boxes).buffer(half, join_style="mitre").buffer(-half, join_style="mitre")
    )
    keep = [g for g in getattr(joined, "geoms", [joined])
            if shapely.contains_xy(g, X[:, 0], X[:, 1]).sum() >= OPENING_MIN_POINTS]  # fmt: skip
    return shapely.union_all(keep) if keep else Polygon()


def stairwells(connectors, level: int):
    """Where the stairs run on `level` (a band STAIR_HALF_WIDTH_M about each stair walk's
    plan track, cut square at its feet, so each foot stays on walkable floor): on the
    lower floor the flight itself, on the upper one the opening it climbs through."""
    parts = [
        shapely.LineString(c.track).buffer(STAIR_HALF_WIDTH_M, cap_style="flat")
        for c in connectors
        if c.kind == "stairs" and level in (c.level_a, c.level_b) and len(c.track) >= 2
    ]
    return shapely.union_all(parts) if parts else Polygon()


def _points_only(points: np.ndarray, cameras: np.ndarray) -> Observations:
    """A cloud given as points and camera centres, as observations without rays."""
    pts = np.asarray(points, float).reshape(-1, 3)
    n, none = len(pts), np.zeros(0, np.int64)
    return Observations(pts, np.zeros(n), np.full(n, 3), np.full(n, 90.0),
                        np.asarray(cameras, float).reshape(-1, 3), none, none)  # fmt: skip


def _build_levels(
    root: Path,
    obs: Observations,
    levels: Levels,
    views: Views | None,
    pois: list[dict] | None,
    p: NavigationParams,
    *,
    rays: bool,
    timings: dict[str, float],
    t0: float,
) -> dict:
    """A map of several floors: a floor plan and a navigation mesh per level (level 0's
    mesh where a one-floor map has its own), the stairs found from the photos' track
    between levels, all listed in nav/levels.json; the floor plan's features of every
    level in one GeoJSON (`properties.level`)."""
    t = time.perf_counter()
    connectors = find_connectors(obs.cameras, levels.labels, levels, _capture_order(obs))
    features, stats, entries, solids = [], [], [], []
    for k, lv in enumerate(levels):
        sub = level_observations(obs, levels, k)
        if rays:
            fp = build_floorplan(sub.points, sub.cameras, p.floorplan, rays=Rays.of(sub),
                                 precise=p.precise_mask(sub))  # fmt: skip
        else:
            fp = build_floorplan(sub.points, sub.cameras, p.floorplan)
        fp.level = lv.index
        # No floor to walk on: a hole seen through, and where the stairs run.
        hole = stairwells(connectors, lv.index)
        if rays:
            hole = hole.union(floor_openings(obs, levels, k, p))
        hole = hole.intersection(fp.boundary)
        if hole.area > 0:  # one obstacle a piece (two flights, a band the outline cuts)
            fp.obstacles += [Obstacle(g, 0.0, 0) for g in getattr(hole, "geoms", [hole])
                             if g.geom_type == "Polygon" and g.area > 0]  # fmt: skip
            fp.walkable = fp.walkable.difference(hole)
            fp.stats["stairwell_m2"] = round(float(hole.area), 3)
        # The plan found the floor layer where the floor has points to show it.
        lv = dataclasses.replace(lv, floor_y=lv.floor_y + fp.stats["floor_y_m"])
        plan = fp.to_geojson()
        features += plan["features"]
        stats.append({"level": lv.index, "floor_y": round(lv.floor_y, 3), **fp.stats})
        solids += [(o.polygon, o.height_m, lv.floor_y) for o in fp.obstacles]
        mesh = build_navmesh(fp.walkable, p.navmesh, meta={"source_points": len(sub.points)})
        save_navmesh(mesh, root / level_navmesh(lv.index))
        entries.append({**lv.to_json(), "navmesh": level_navmesh(lv.index),
                        "triangles": len(mesh.triangles)})  # fmt: skip
    timings["floorplan"] = time.perf_counter() - t
    plan = {"type": "FeatureCollection", "features": features,
            "properties": {"schema": GEOJSON_SCHEMA, "params": asdict(p.floorplan),
                           "levels": stats}}  # fmt: skip
    (root / FLOORPLAN).parent.mkdir(parents=True, exist_ok=True)
    (root / FLOORPLAN).write_text(json.dumps(plan))
    (root / OBSTACLES_OBJ).write_text(obstacles_obj(solids))
    doc = {"schema": LEVELS_SCHEMA, "levels": entries,
           "connectors": [c.to_json() for c in connectors]}  # fmt: skip
    (root / LEVELS).write_text(json.dumps(doc, indent=2))
    built = {"levels": entries, "connectors": doc["connectors"], "floorplan": {"levels": stats}}
    return _finish(root, p, views, pois, timings, t0, built)


def _add_to_manifest(root: Path) -> None:
    """List the nav files in the bundle manifest, when the bundle has one."""
    path = root / "manifest.json"
    if not path.is_file():
        return
    manifest = json.loads(path.read_text())
    files = set(manifest.get("files", []))
    files.update(q.relative_to(root).as_posix() for q in (root / NAV_DIR).rglob("*") if q.is_file())
    manifest["files"] = sorted(files)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(manifest, indent=2))
    tmp.replace(path)
