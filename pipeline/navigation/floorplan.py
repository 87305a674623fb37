"""Floor plan from a metric point cloud (build side).

Steps, each with its parameter in `FloorplanParams`:
1. Drop outliers (open3d statistical outlier removal).
2. Drop floor points (below a height threshold, and below and around every camera, since a
   photographer stood in free space) and ceiling points (a dense layer above the cameras).
3. Infer the room outline from the wall points and the cameras (concave hull).
4. Cluster the remaining points in plan with a gap of about 0.5 m (scipy k-d tree on a
   plan grid, connected components) and keep clusters of at least `min_points` points.
5. Outline each cluster with shapely's concave hull; furniture (a low cluster) with its
   convex hull, or its rectangle when two sides of a box are seen. A table top sampled by
   a few points at one height (a horizontal surface) is an obstacle too.
6. Walkable area = room minus obstacles; the whole thing is written as GeoJSON (plan
   coordinates `[x, z]`) and extruded into an OBJ mesh.

World frame (DESIGN.md): metres, +Y up, floor at y = 0, plan coordinates (x, z).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from shapely.geometry import MultiPolygon, Polygon, mapping

GEOJSON_SCHEMA = "indoornav-floorplan/1"


class FloorplanError(ValueError):
    """The cloud cannot give a floor plan (too few points, no cameras, not metric)."""


@dataclass(frozen=True)
class FloorplanParams:
    # Points lower than this are floor (m). Rendered and reconstructed floors are within a
    # few centimetres of y = 0 after geo-referencing; furniture legs start at the floor but
    # have enough points above 8 cm.
    floor_height_m: float = 0.08
    # The floor layer is searched within this distance of y = 0 (m).
    floor_search_m: float = 0.3
    # Below and around each camera centre (plan radius, m) everything lower than
    # `camera_floor_height_m` is floor: the photographer stood there, so it is free space.
    camera_clear_radius_m: float = 0.45
    camera_floor_height_m: float = 0.5
    # A point layer this close below the estimated ceiling is ceiling (m).
    ceiling_margin_m: float = 0.25
    # Obstacles higher than this above the floor do not block a walking person (m); points
    # above it are kept only for the room outline.
    max_obstacle_height_m: float = 2.4
    # Statistical outlier removal (open3d): neighbours and standard-deviation ratio; off by
    # default: it judges a point against the cloud's mean density, so it removes the few
    # points a photo map has on a table top or a chair (the small scene's reconstruction
    # has 18 on its 1.1 m^2 table, 0.3-0.9 m apart). The map's points already passed
    # track-length and reprojection checks; isolated ones go by the radius test below.
    outlier_neighbors: int = 16
    outlier_std_ratio: float | None = None
    # Radius outlier removal: a point needs this many others within the radius (3D, m).
    outlier_min_neighbors: int = 2
    outlier_radius_m: float = 0.5
    # Sparse points between obstacles (mismatched features, floating noise) would chain
    # obstacles together through the 0.5 m gap: a point needs this many others within
    # `density_radius_m` in plan to count.
    density_radius_m: float = 0.5
    min_neighbors: int = 1
    # Camera centres farther than this outside the cloud's 1-99 percentile box are wrong
    # registrations and ignored (m).
    camera_margin_m: float = 1.0
    # Points farther than this from every camera centre, in plan, are dropped (m).
    max_view_m: float = 10.0
    # Plan grid for clustering (m): points are binned first so that a dense cloud does not
    # produce millions of neighbour pairs.
    grid_m: float = 0.05
    # Two cells closer than this belong to one obstacle (m); the study used 0.5 m.
    cluster_gap_m: float = 0.5
    # Inside a dense cluster (median of at least `trim_dense` points within 0.2 m), points
    # with fewer than `trim_min` others within `trim_radius_m` are strays and do not shape
    # its outline. On full-1's reconstruction (all points within 4 px, before the
    # precision filter of NavigationParams), 0.35 / 0.25 / 0.2 / 0.15 m gave walkable IoU
    # 0.907 / 0.915 / 0.912 / 0.919, precision 0.993 / 0.991 / 0.982 / 0.977 and routes at
    # most 1.065 / 1.055 / 1.048 / 1.049 x optimal: 0.25 keeps the precision.
    trim_dense: int = 10
    trim_radius_m: float = 0.25
    trim_min: int = 3
    # Smaller clusters are noise.
    min_points: int = 10
    # A cluster no higher than this (95th percentile, m) is furniture (a table with its
    # chairs, a desk, a cabinet): its outline is its convex hull. A photo map samples such
    # things at their edges, legs and chair backs, and the concave outline of those left
    # most of full-1's table_2 walkable (its worst route was 1.019 x optimal with either
    # outline). 0: off.
    low_hull_m: float = 1.3
    # ... or, when two adjacent sides of its minimum rotated rectangle are each lined with
    # points (within 6 cm) along this share of their length, a box seen from two sides
    # (a desk whose other sides are plain): the rectangle. The small scene's desk: sides
    # 1.0 / 1.0 / 0.12 / 0.43, its convex hull left a corner a route crossed; full-1's
    # table groups: at most 0.41. 0: off.
    box_side_cover: float = 0.6
    # Horizontal surfaces (table tops, desks, seats) are seen at grazing angles and sampled
    # by a few points, often farther apart than the cluster gap (full-1's table_3: 5 points
    # on 1.4 m^2, 0.5-0.7 m apart; without this a route crossed its corner). Points between
    # these heights (m), in layers 2 x `surface_dy_m` thick, within `surface_gap_m` of each
    # other in plan, form a surface; with at least `surface_min_points` points and at most
    # `surface_max_extent_m` across (furniture, not the boards of two shelves), its convex
    # hull is an obstacle. 0 points: off.
    surface_min_m: float = 0.3
    surface_max_m: float = 1.3
    surface_dy_m: float = 0.03
    surface_gap_m: float = 0.75
    surface_min_points: int = 5
    surface_max_extent_m: float = 2.5
    # A point with at least 2 others within `surface_plumb_m` in plan but more than
    # `surface_plumb_dy_m` above or below it is on something upright, not a surface.
    surface_plumb_m: float = 0.1
    surface_plumb_dy_m: float = 0.1
    # shapely concave hull ratio for each obstacle (0 = tightest, 1 = convex hull). A photo
    # map samples furniture sparsely (table corners, a chair's back), and tight hulls of
    # such clusters leave C shapes that routes cut through: on the small scene's
    # reconstruction the obstacle IoU was 0.45 at 0.3 and 0.53 at 1.0.
    hull_ratio: float = 1.0
    # ... but no hull edge longer than this (m), so that a long thin cluster along a wall is
    # not closed into a wedge over the floor (full-1's reconstruction: walkable IoU 0.835
    # with convex hulls only), and then a closing (buffer out and back in, m) that fills
    # the notches such a hull cuts into a table. 0: convex hulls only.
    obstacle_hull_edge_m: float = 1.0
    hull_close_m: float = 0.5
    # An obstacle whose points form a strip at most thin_m deep, seen from one side only,
    # is the face of something solid: it is extended by thin_depth_m away from the cameras
    # (the small scene's walk saw one face of a 0.5 m pillar; 0: off).
    thin_m: float = 0.15
    thin_depth_m: float = 0.4
    # ... and at least this long (m): the small scene's pillar face is a 0.27 m strip of
    # points within 1 px (NavigationParams; 0.37 m with those up to 4 px).
    thin_long_m: float = 0.2
    # Obstacle outlines grow by this much (m): points sample a surface, so the hull of the
    # samples lies inside the true outline by about the sample spacing.
    obstacle_margin_m: float = 0.0
    # Room outline: concave hull ratio of the wall points and camera centres.
    # Room outline: concave hull whose edges are at most this long (m). Walls of a photo
    # map are sampled only where they have texture (posters, shelves), so the outline must
    # bridge plain stretches; shorter edges would carve into the room between them.
    room_hull_edge_m: float = 2.5
    # Plan cell of the room outline's input (m): it only needs the outer walls.
    room_grid_m: float = 0.2
    # A hull edge inside the outline's minimum rotated rectangle with map points along
    # less than this share of its length is a bridge over a plain wall, not a wall.
    room_wall_support: float = 0.5
    # Points within this distance of the room outline are wall (m).
    wall_band_m: float = 0.15
    # Free-floor slivers narrower than twice this are removed (m): nobody walks there and
    # they come from gaps between an obstacle and the wall behind it.
    sliver_m: float = 0.1
    # Outlines are simplified with this tolerance (m) to keep the mesh small.
    simplify_m: float = 0.04


@dataclass
class Obstacle:
    polygon: Polygon
    height_m: float
    n_points: int
    # Mean plan direction from the cameras towards its points, when known.
    view_dir: tuple[float, float] | None = None


@dataclass
class Floorplan:
    boundary: Polygon
    obstacles: list[Obstacle]
    walkable: Polygon | MultiPolygon
    params: FloorplanParams = field(default_factory=FloorplanParams)
    stats: dict = field(default_factory=dict)

    def to_geojson(self) -> dict:
        feats = [
            {
                "type": "Feature",
                "properties": {"kind": "boundary"},
                "geometry": mapping(self.boundary),
            }
        ]
        for i, ob in enumerate(self.obstacles):
            feats.append(
                {
                    "type": "Feature",
                    "properties": {
                        "kind": "obstacle",
                        "id": i,
                        "height_m": round(ob.height_m, 3),
                        "n_points": ob.n_points,
                    },
                    "geometry": mapping(ob.polygon),
                }
            )
        feats.append(
            {
                "type": "Feature",
                "properties": {"kind": "walkable", "area_m2": round(self.walkable.area, 3)},
                "geometry": mapping(self.walkable),
            }
        )
        return {
            "type": "FeatureCollection",
            "properties": {"schema": GEOJSON_SCHEMA, "params": asdict(self.params), **self.stats},
            "features": feats,
        }


def _kth_neighbor_distance(tree: cKDTree, pts: np.ndarray, k: int) -> np.ndarray:
    """Distance from each point to its k-th nearest other point (inf when there are fewer).

    "At least k others within r" is "k-th distance <= r": a k-NN query costs the same at
    any density, where counting neighbours in a radius grows with it (a dense photo map
    has thousands of points within 0.5 m of a bookcase face)."""
    if k <= 0 or len(pts) == 0:
        return np.zeros(len(pts))
    if tree.n <= k:
        return np.full(len(pts), np.inf)
    d, _ = tree.query(pts, k=k + 1)
    return np.asarray(d).reshape(len(pts), -1)[:, k]


def _remove_outliers(points: np.ndarray, p: FloorplanParams) -> np.ndarray:
    """Mask of inliers: isolated points out (fewer than `outlier_min_neighbors` others
    within `outlier_radius_m`, scipy k-d tree), then, when `outlier_std_ratio` is set,
    open3d's statistical outlier removal."""
    mask = np.ones(len(points), bool)
    if len(points) <= max(p.outlier_neighbors, p.outlier_min_neighbors + 1):
        return mask
    kth = _kth_neighbor_distance(cKDTree(points), points, p.outlier_min_neighbors)
    mask &= kth <= p.outlier_radius_m
    if p.outlier_std_ratio is not None:
        import open3d as o3d  # heavy import: only the build side needs it

        kept = np.flatnonzero(mask)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[kept].astype(np.float64)))
        _, idx = pc.remove_statistical_outlier(p.outlier_neighbors, p.outlier_std_ratio)
        mask[:] = False
        mask[kept[np.asarray(idx, dtype=int)]] = True
    return mask


def _estimate_ceiling(y: np.ndarray, cam_y: np.ndarray, p: FloorplanParams) -> float:
    """Height of the ceiling layer, or +inf when the cloud has none.

    The ceiling is the densest 5 cm height bin above the highest camera (plus 0.3 m) that
    holds at least 2% of the points and has few points above it; without such a bin the
    cloud simply has no ceiling."""
    lo = float(cam_y.max()) + 0.3
    above = y[y > lo]
    if len(above) < 0.02 * len(y) or len(above) < 50:
        return float("inf")
    bins = np.arange(lo, float(above.max()) + 0.1, 0.05)
    if len(bins) < 2:
        return float("inf")
    hist, edges = np.histogram(above, bins=bins)
    k = int(np.argmax(hist))
    if hist[k] < 0.02 * len(y):
        return float("inf")
    # A ceiling is the top of the room: a dense layer with more points well above it is
    # the top of the shelves or of the wall posters (a cloud whose photos hardly look up:
    # the small scene's walk put its "ceiling" at 2.12 m of 3 m and removed a pillar).
    if (above > edges[k + 1] + 0.15).sum() > 0.1 * hist[k]:
        return float("inf")
    return float(edges[k])


def _extrude_thin(obstacles: list, room: Polygon, p: FloorplanParams) -> int:
    """A photo map often sees a solid thing from one side only (a pillar passed on one
    side): its points are a strip no deeper than `thin_m`. Something stands behind such a
    face, so the strip is extended by `thin_depth_m` away from the cameras that saw it
    (the obstacle's mean viewing direction). Returns how many were extended."""
    n = 0
    for k, o in enumerate(obstacles):
        if o.view_dir is None:
            continue
        rect = o.polygon.minimum_rotated_rectangle
        if not isinstance(rect, Polygon) or rect.is_empty:
            continue
        c = np.asarray(rect.exterior.coords)[:4]
        e1, e2 = c[1] - c[0], c[2] - c[1]
        long_, short = (e1, e2) if np.linalg.norm(e1) >= np.linalg.norm(e2) else (e2, e1)
        if np.linalg.norm(short) > p.thin_m or np.linalg.norm(long_) < p.thin_long_m:
            continue
        normal = np.array([-long_[1], long_[0]]) / np.linalg.norm(long_)
        facing = float(np.dot(o.view_dir, normal))
        if abs(facing) < 0.3:  # seen edge-on: no side to extend to
            continue
        away = normal * np.sign(facing)
        slab = shapely.convex_hull(shapely.multipoints(np.vstack([c, c + away * p.thin_depth_m])))
        poly = _as_polygon(shapely.union_all([o.polygon, slab]).intersection(room))
        if isinstance(poly, Polygon) and not poly.is_empty:
            obstacles[k] = Obstacle(poly, o.height_m, o.n_points, o.view_dir)
            n += 1
    return n


def _horizontal_surfaces(xz: np.ndarray, y: np.ndarray, p: FloorplanParams) -> list:
    """[(convex hull, height, points)] of the horizontal surfaces among these points.

    Heights are cut into layers 2 x `surface_dy_m` thick (twice, offset by half a layer,
    so that a surface on a layer boundary is whole in one of them); within a layer, points
    within `surface_gap_m` in plan are one group. Layers, not a 3-D distance: a chair
    back or a shelf face has points at every height and would chain all layers together."""
    sel = (y >= p.surface_min_m) & (y <= p.surface_max_m)
    pts, hs = xz[sel], y[sel]
    out = []
    if len(pts) < p.surface_min_points:
        return out
    layer = 2 * p.surface_dy_m
    for offset in (0.0, p.surface_dy_m):
        key = np.floor((hs - offset) / layer).astype(int)
        for k in np.unique(key):
            idx = np.flatnonzero(key == k)
            if len(idx) < p.surface_min_points:
                continue
            pairs = cKDTree(pts[idx]).query_pairs(p.surface_gap_m, output_type="ndarray")
            n = len(idx)
            graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            n_comp, label = connected_components(graph, directed=False)
            for c in np.flatnonzero(np.bincount(label, minlength=n_comp) >= p.surface_min_points):
                members = pts[idx[label == c]]
                hull = shapely.convex_hull(shapely.multipoints(members))
                if not isinstance(hull, Polygon) or hull.area < 0.05:
                    continue
                rect = np.asarray(hull.minimum_rotated_rectangle.exterior.coords)
                if np.linalg.norm(np.diff(rect, axis=0), axis=1).max() > p.surface_max_extent_m:
                    continue
                h = float(np.median(hs[idx[label == c]]))
                out.append((hull.buffer(p.grid_m / 2, quad_segs=2), h, len(members)))
    return out


def _add_surfaces(obstacles: list, pts: np.ndarray, floor_y: float, room: Polygon, p) -> int:
    """Horizontal surfaces (FloorplanParams.surface_min_m) join the obstacle they overlap
    most, or stand as obstacles of their own. Returns how many were found."""
    xz, y = pts[:, [0, 2]], pts[:, 1] - floor_y
    inside = shapely.contains_xy(room, xz[:, 0], xz[:, 1]) & (y > p.floor_height_m)
    inside &= shapely.distance(room.exterior, shapely.points(xz)) > p.wall_band_m
    # Only points with nothing straight above or below them: a chair back, a shelf face
    # or a pillar has points at every height, and layers cut through it would join
    # neighbouring things (on a dense cloud sampled from full-1's true geometry, walkable
    # IoU fell from 0.959 to 0.934 without this test).
    if p.surface_plumb_m > 0 and inside.any():
        idx = np.flatnonzero(inside)
        band = idx[(y[idx] >= p.surface_min_m) & (y[idx] <= p.surface_max_m)]
        # Neighbours within the radius in plan, less those also within the height step
        # (an ellipsoid: height scaled to the radius): the rest lie above or below.
        r = p.surface_plumb_m
        flat = cKDTree(xz[idx]).query_ball_point(xz[band], r, return_length=True)
        q = np.column_stack([xz, y * (r / p.surface_plumb_dy_m)])
        level = cKDTree(q[idx]).query_ball_point(q[band], r, return_length=True)
        inside[band[(flat - level) >= 2]] = False
        inside[idx[(y[idx] < p.surface_min_m) | (y[idx] > p.surface_max_m)]] = False
    surfaces = _horizontal_surfaces(xz[inside], y[inside], p)
    for poly, h, n_pts in surfaces:
        poly = _largest(_as_polygon(poly.intersection(room)))
        if poly.is_empty:
            continue
        hit = [k for k, o in enumerate(obstacles) if o.polygon.intersects(poly)]
        if hit:
            k = max(hit, key=lambda k: obstacles[k].polygon.intersection(poly).area)
            o = obstacles[k]
            merged = _largest(_as_polygon(o.polygon.union(poly)))
            obstacles[k] = Obstacle(merged, max(o.height_m, h), o.n_points, o.view_dir)
        else:
            obstacles.append(Obstacle(poly, h, n_pts, None))
    return len(surfaces)


def _is_box(hull, members: np.ndarray, p: FloorplanParams) -> bool:
    """Two adjacent sides of the hull's minimum rotated rectangle lined with points
    (FloorplanParams.box_side_cover)."""
    rect = hull.minimum_rotated_rectangle
    if not isinstance(rect, Polygon) or rect.is_empty:
        return False
    corners = np.asarray(rect.exterior.coords)
    tree = cKDTree(members)
    cover = []
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        length = float(np.linalg.norm(b - a))
        if length < 1e-6:
            return False
        samples = a + np.outer(np.arange(0.025, length, 0.05) / length, b - a)
        cover.append(float((tree.query(samples)[0] <= 0.06).mean()))
    return any(
        min(cover[k], cover[(k + 1) % len(cover)]) >= p.box_side_cover for k in range(len(cover))
    )


def _edge_ratio(pts: np.ndarray, max_edge_m: float) -> float | None:
    """The shapely/GEOS concave-hull ratio that keeps hull edges up to `max_edge_m`: GEOS
    takes the limit as a share of the Delaunay triangulation's edge-length range. None when
    the points are degenerate (collinear)."""
    from scipy.spatial import Delaunay, QhullError

    try:
        tri = Delaunay(pts)
    except (QhullError, ValueError):
        return None
    s = tri.simplices
    e = np.vstack([s[:, [0, 1]], s[:, [1, 2]], s[:, [2, 0]]])
    lengths = np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1)
    lo, hi = float(lengths.min()), float(lengths.max())
    return float(np.clip((max_edge_m - lo) / max(hi - lo, 1e-9), 0.0, 1.0))


def _room_outline(cells: np.ndarray, p: FloorplanParams) -> Polygon:
    """Concave hull with edges up to `room_hull_edge_m`, completed to its minimum rotated
    rectangle where the hull only bridges a plain stretch of wall.

    A hull edge that cuts a corner of the rectangle is either a real wall (an L-shaped
    room: points all along it) or a bridge over walls without features (points only at its
    ends). Bridged pieces are filled, real walls kept."""

    ratio = _edge_ratio(cells, p.room_hull_edge_m)
    ratio = 1.0 if ratio is None else ratio
    hull = _largest(_as_polygon(shapely.concave_hull(shapely.multipoints(cells), ratio=ratio)))
    rect = shapely.orient_polygons(hull.minimum_rotated_rectangle)
    gaps = _as_polygon(rect.difference(hull))
    tree = cKDTree(cells)
    room = hull
    for piece in getattr(gaps, "geoms", [gaps]):
        if piece.is_empty or piece.area < 0.25:
            continue
        inner = piece.boundary.difference(rect.exterior.buffer(0.05))
        if inner.is_empty or inner.length <= 0:
            continue
        samples = shapely.get_coordinates(
            shapely.line_interpolate_point(inner, np.arange(0.0, inner.length, 0.1))
        )
        supported = tree.query_ball_point(samples, 0.2, return_length=True) > 0
        if supported.mean() < p.room_wall_support:
            room = room.union(piece)
    room = _largest(_as_polygon(room))
    if room.area >= 0.995 * rect.area:
        return rect
    return room.simplify(p.simplify_m)


def _estimate_floor(y: np.ndarray, p: FloorplanParams) -> float:
    """Height of the densest 2 cm layer within +-`floor_search_m` of y = 0, or 0 when the
    cloud has no clear floor layer there (then y = 0 is the best we know)."""
    near = y[np.abs(y) < p.floor_search_m]
    if len(near) < max(50, 0.01 * len(y)):
        return 0.0
    hist, edges = np.histogram(
        near, bins=np.arange(-p.floor_search_m, p.floor_search_m + 1e-9, 0.02)
    )
    k = int(np.argmax(hist))
    # A floor layer is a clear peak holding a fair share of the cloud; a photo map of
    # plain floor tiles has next to no floor points, and then y = 0 stands.
    if hist[k] < 3 * np.median(hist) or hist[k] < 0.02 * len(y):
        return 0.0
    sel = near[(near >= edges[k] - 0.02) & (near < edges[k + 1] + 0.02)]
    return float(np.median(sel))


def _as_polygon(geom) -> Polygon | MultiPolygon:
    """Keep only the areal parts of a shapely result."""
    geom = shapely.make_valid(geom)
    if isinstance(geom, Polygon | MultiPolygon):
        return geom
    polys = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon | MultiPolygon)]
    return shapely.union_all(polys) if polys else Polygon()


def _largest(geom) -> Polygon:
    if isinstance(geom, MultiPolygon):
        return max(geom.geoms, key=lambda g: g.area)
    return geom


def _grid_cells(xz: np.ndarray, grid: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unique plan cells: (cell centres, point -> cell index, points per cell)."""
    keys = np.floor(xz / grid).astype(np.int64)
    uniq, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    return (uniq + 0.5) * grid, inverse.ravel(), counts


def build_floorplan(
    points: np.ndarray,
    camera_centers: np.ndarray,
    params: FloorplanParams | None = None,
    view_dirs: np.ndarray | None = None,
) -> Floorplan:
    """Floor plan from world-frame points (N, 3) and camera centres (M, 3); `view_dirs`
    (N, 2), each point's mean viewing direction in plan, lets a face seen from one side
    stand for the solid behind it (FloorplanParams.thin_m)."""
    p = params or FloorplanParams()
    t0 = time.perf_counter()
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    cams = np.asarray(camera_centers, dtype=float).reshape(-1, 3)
    if len(points) < 100:
        raise FloorplanError(f"{len(points)} points: too few for a floor plan (need 100)")
    if len(cams) == 0:
        raise FloorplanError("no camera positions: the free space cannot be inferred")
    finite = np.isfinite(points).all(axis=1)
    vdir = None
    if view_dirs is not None:
        vdir = np.asarray(view_dirs, dtype=float).reshape(-1, 2)
        if len(vdir) != len(points):
            raise FloorplanError(f"{len(vdir)} view directions for {len(points)} points")
        vdir = vdir[finite]
    points = points[finite]
    stats: dict = {"points_in": int(len(points))}

    # A photo registered with a wrong pose (a structure-less fallback can place one
    # kilometres away) is no photographer: cameras outside the bulk of the cloud go.
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    sane = np.all((cams >= lo - p.camera_margin_m) & (cams <= hi + p.camera_margin_m), axis=1)
    stats["cameras_dropped"] = int((~sane).sum())
    cams = cams[sane]
    if len(cams) == 0:
        raise FloorplanError("no camera position lies within the point cloud")
    keep = _remove_outliers(points, p)
    # Far from every photographer a point is a wrong match (some land hundreds of metres
    # away, in groups the neighbour test keeps); one would blow up the room outline.
    far = cKDTree(cams[:, [0, 2]]).query(points[:, [0, 2]])[0] > p.max_view_m
    stats["far_removed"] = int((far & keep).sum())
    keep &= ~far
    stats["outliers_removed"] = int((~keep).sum())
    # Horizontal surfaces are sought among every point the far test keeps: a table top's
    # points are often too far apart for the outlier test.
    surf_pts = points[~far]
    points = points[keep]
    vdir = vdir[keep] if vdir is not None else None
    # Heights are taken from the floor layer the cloud shows: geo-referencing puts it near
    # y = 0, but a few centimetres off would turn the whole floor into obstacles.
    floor_y = _estimate_floor(points[:, 1], p)
    stats["floor_y_m"] = round(floor_y, 3)
    y = points[:, 1] - floor_y
    cams = cams - [0.0, floor_y, 0.0]
    xz = points[:, [0, 2]]
    cam_xz = cams[:, [0, 2]]

    ceiling = _estimate_ceiling(y, cams[:, 1], p)
    stats["ceiling_m"] = None if not np.isfinite(ceiling) else round(ceiling, 3)
    not_ceiling = y < ceiling - p.ceiling_margin_m
    floor = y < p.floor_height_m
    # Below and around the photographers: floor and whatever noise lies on it.
    near_cam = np.zeros(len(points), bool)
    for idx in cKDTree(xz).query_ball_point(cam_xz, p.camera_clear_radius_m):
        near_cam[idx] = True
    near_cam &= y < p.camera_floor_height_m
    stats["floor_removed"] = int((floor | near_cam).sum())
    stats["ceiling_removed"] = int((~not_ceiling).sum())

    # Room outline: every point (floor and ceiling too: they reach the walls where a plain
    # wall has no features) and the cameras. Walls bound that set, so a tight concave hull
    # follows them. Cells with a single point are dropped: stray points outside the room.
    if (not_ceiling & ~floor).sum() < 100:
        raise FloorplanError("almost every point is floor or ceiling: no walls or furniture")
    cells, _, counts = _grid_cells(xz, p.room_grid_m)
    near = cKDTree(cells).query_ball_point(cells, 0.3, return_length=True)
    room_cells = np.vstack([cells[(counts >= 2) | (near >= 2)], cam_xz])
    room = _room_outline(room_cells, p)
    if room.is_empty or room.area < 1.0:
        raise FloorplanError("room outline is empty or smaller than 1 m^2: is the map metric?")
    stats["room_vertices"] = len(room.exterior.coords) - 1
    ring = room.exterior

    cand = not_ceiling & ~floor & ~near_cam & (y < p.max_obstacle_height_m)
    cxz, cy = xz[cand], y[cand]
    cvd = vdir[cand] if vdir is not None else None
    # Wall points: those in a band along the outline. They define the room, not obstacles.
    dist_to_ring = shapely.distance(ring, shapely.points(cxz))
    interior = dist_to_ring > p.wall_band_m
    cxz, cy = cxz[interior], cy[interior]
    cvd = cvd[interior] if cvd is not None else None
    stats["wall_points"] = int((~interior).sum())
    # The hull runs along the outermost wall samples; the wall surface is where they are
    # dense, so move the outline in by the median depth of the wall band.
    wall_depth = float(np.median(dist_to_ring[~interior])) if (~interior).any() else 0.0
    room = _largest(_as_polygon(room.buffer(-wall_depth, join_style="mitre")))
    stats["wall_inset_m"] = round(wall_depth, 3)

    dense = _kth_neighbor_distance(cKDTree(cxz), cxz, p.min_neighbors) <= p.density_radius_m
    stats["sparse_removed"] = int((~dense).sum())
    cxz, cy = cxz[dense], cy[dense]
    cvd = cvd[dense] if cvd is not None else None

    obstacles: list[Obstacle] = []
    if len(cxz) >= p.min_points:
        centres, inverse, counts = _grid_cells(cxz, p.grid_m)
        # Cells, not points, are linked: a gap of `cluster_gap_m` between cell centres.
        pairs = cKDTree(centres).query_pairs(p.cluster_gap_m, output_type="ndarray")
        n = len(centres)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        n_comp, label = connected_components(graph, directed=False)
        point_label = label[inverse]
        pts_per = np.bincount(point_label, minlength=n_comp)
        for c in range(n_comp):
            if pts_per[c] < p.min_points:
                continue
            members = cxz[point_label == c]
            # A stray point (a wrong match) joined to a dense cluster would stretch its hull
            # into the aisle: in a dense cluster, points with fewer than `trim_min` others
            # within `trim_radius_m` go. A sparse cluster (a table top) keeps all.
            tree = cKDTree(members)
            if np.median(_kth_neighbor_distance(tree, members, p.trim_dense - 1)) <= 0.2:
                members = members[
                    _kth_neighbor_distance(tree, members, p.trim_min) <= p.trim_radius_m
                ]
            cell_pts, _, _ = _grid_cells(members, p.grid_m)
            hull = shapely.concave_hull(shapely.multipoints(cell_pts), ratio=p.hull_ratio)
            # Half a cell: cells are centres of p.grid_m squares.
            pad = p.grid_m / 2
            if float(np.percentile(cy[point_label == c], 95)) <= p.low_hull_m:
                # The points themselves, not their cells: a convex hull needs no binning,
                # and the half cell it would add lengthened full-1's worst route by 0.3%.
                hull = shapely.convex_hull(shapely.multipoints(members))
                pad = 0.0
                if p.box_side_cover > 0 and _is_box(hull, members, p):
                    hull = hull.minimum_rotated_rectangle
            elif p.obstacle_hull_edge_m and len(cell_pts) >= 4:
                # A cluster that follows a wall (a row of cabinets, posters seen off the
                # wall) is long and thin: its full hull is a wedge across the floor. Hull
                # edges up to obstacle_hull_edge_m follow it; a closing by
                # hull_close_m then fills the notches such a hull cuts into a sparsely
                # sampled table or chair.
                ratio = _edge_ratio(cell_pts, p.obstacle_hull_edge_m)
                if ratio is not None:
                    hull = shapely.concave_hull(shapely.multipoints(cell_pts), ratio=ratio)
                    if p.hull_close_m > 0:
                        hull = hull.buffer(p.hull_close_m, quad_segs=4).buffer(
                            -p.hull_close_m, quad_segs=4
                        )
            poly = _as_polygon(hull.buffer(pad + p.obstacle_margin_m, quad_segs=2))
            poly = _as_polygon(poly.intersection(room)).simplify(p.simplify_m)
            if poly.is_empty or poly.area < 1e-3:
                continue
            h = float(np.percentile(cy[point_label == c], 95))
            vd = None
            if cvd is not None:
                m = cvd[point_label == c].mean(axis=0)
                if np.linalg.norm(m) > 0.5:  # the cameras agree on a side
                    vd = tuple(float(v) for v in m / np.linalg.norm(m))
            for part in getattr(poly, "geoms", [poly]):
                obstacles.append(Obstacle(part, h, int(pts_per[c]), vd))
    stats["clusters"] = len(obstacles)
    if p.thin_depth_m > 0:
        stats["thin_extruded"] = _extrude_thin(obstacles, room, p)
    if p.surface_min_points > 0:  # after: a surface joined to a face makes it look deep
        stats["surfaces"] = _add_surfaces(obstacles, surf_pts, floor_y, room, p)

    blocked = shapely.union_all([o.polygon for o in obstacles]) if obstacles else Polygon()
    walkable = _as_polygon(room.difference(blocked))
    # Opening: removes slivers between obstacles and walls that nobody can walk through.
    walkable = _as_polygon(
        walkable.buffer(-p.sliver_m, join_style="mitre").buffer(p.sliver_m, join_style="mitre")
    )
    walkable = _as_polygon(walkable.intersection(room).difference(blocked))
    # Keep free floor that a photographer can reach; pieces without cameras are tiny
    # enclosed gaps (behind furniture) that the route could never use.
    parts = list(getattr(walkable, "geoms", [walkable]))
    cam_pts = shapely.points(cam_xz)
    reach = [g for g in parts if shapely.intersects(g, cam_pts).any() or g.area > 2.0]
    walkable = shapely.union_all(reach) if reach else walkable
    stats["walkable_area_m2"] = round(float(walkable.area), 3)
    stats["build_s"] = round(time.perf_counter() - t0, 3)
    return Floorplan(room, obstacles, walkable, p, stats)


def write_geojson(fp: Floorplan, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(fp.to_geojson()))
    return path


def obstacles_obj(obstacles: list[tuple[Polygon, float]]) -> str:
    """Obstacle outlines extruded from y = 0 to their height, as Wavefront OBJ text.

    Side walls are quads; caps are triangulated with `triangle` so concave outlines close."""
    import triangle as tr

    lines = ["# indoornav obstacles: world frame, metres, +Y up"]
    base = 1
    for k, (poly, h) in enumerate(obstacles):
        poly = shapely.orient_polygons(poly)
        ring = np.asarray(poly.exterior.coords)[:-1]
        n = len(ring)
        if n < 3:
            continue
        lines.append(f"o obstacle_{k}")
        for x, z in ring:
            lines.append(f"v {x:.4f} 0 {z:.4f}")
        for x, z in ring:
            lines.append(f"v {x:.4f} {h:.4f} {z:.4f}")
        for i in range(n):
            j = (i + 1) % n
            a, b, c, d = base + i, base + j, base + n + j, base + n + i
            lines.append(f"f {a} {d} {c} {b}")
        seg = np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)
        t = tr.triangulate({"vertices": ring, "segments": seg}, "p")
        # Caps reuse the ring vertices; Triangle adds none with plain "p" on a simple ring.
        if len(t["vertices"]) == n:
            for a, b, c in t["triangles"]:
                lines.append(f"f {base + n + a} {base + n + c} {base + n + b}")
                lines.append(f"f {base + a} {base + b} {base + c}")
        base += 2 * n
    return "\n".join(lines) + "\n"
