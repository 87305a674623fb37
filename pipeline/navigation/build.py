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

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.navigation.floorplan import (
    FloorplanError,
    FloorplanParams,
    Rays,
    build_floorplan,
    obstacles_obj,
    write_geojson,
)
from pipeline.navigation.meshfile import (
    FLOORPLAN,
    NAV_DIR,
    NAV_REPORT,
    NAVMESH,
    OBSTACLES_OBJ,
    POIS,
    VIEWS,
    NavMeshFormatError,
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

    def subset(self, mask: np.ndarray) -> Observations:
        """The points in `mask` and their observations (cameras unchanged)."""
        remap = np.full(len(self.points), -1, np.int64)
        remap[mask] = np.arange(int(mask.sum()))
        keep = mask[self.obs_point]
        return Observations(self.points[mask], self.error_px[mask], self.track[mask],
                            self.angle_deg[mask], self.cameras, remap[self.obs_point[keep]],
                            self.obs_cam[keep])  # fmt: skip


@dataclass(frozen=True)
class NavigationParams:
    floorplan: FloorplanParams = field(default_factory=FloorplanParams)
    navmesh: NavMeshParams = field(default_factory=NavMeshParams)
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
    if views is not None:
        views.save(root / VIEWS)
    save_pois(pois or [], root / POIS)
    timings["total"] = time.perf_counter() - t0
    root.mkdir(parents=True, exist_ok=True)
    report = {
        "schema": "indoornav-nav-report/1",
        "available": True,
        "params": asdict(p),
        "floorplan": fp.stats,
        "navmesh": mesh.meta,
        "views": 0 if views is None else len(views.names),
        "pois": len(pois or []),
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    (root / NAV_REPORT).write_text(json.dumps(report, indent=2))
    _add_to_manifest(root)
    return report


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
