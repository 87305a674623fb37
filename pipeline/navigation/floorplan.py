"""Floor plan from a metric point cloud (build side).

`build_floorplan` runs these stages, each a function of its own with its parameters in
`FloorplanParams` (metres unless a name says otherwise):
1. `select_cameras`: cameras with wrong registrations (far outside the cloud) go.
2. `clean_cloud`: isolated points and points far from every camera go.
3. `floor_and_ceiling`: the floor layer's height and the ceiling layer, if any.
4. `room_outline`: the outline from the wall points and the cameras (concave hull).
5. `free_space` (when the map's rays are given): every observation's ray, camera centre
   to point, is carved into a voxel grid (`occupancy.py`, log-odds as in OctoMap); a point
   whose voxel the rays cross more than points fill is a stray, one that nothing crossed
   is evidence, however imprecise its triangulation.
6. `obstacle_points`: the points that can shape obstacles (not floor, ceiling, wall band,
   the space below a camera, nor sparse specks).
7. `cluster_obstacles`: clusters in plan, outlined (furniture by its convex hull or the
   rectangle of a box seen from two sides), faces seen from one side extruded, table tops
   sampled by a few points at one height added (`_add_surfaces`).
   `solid_shadows` (with rays): footprints that no ray crossed below some height while
   rays passed around them lower: plain cabinets and chair seats with too few points.
8. `unknown_area` (with rays): the part of the room that no ray crossed, no camera
   looked across and no camera stood on: not walkable, and written as its own kind.
9. `walkable_area`: the room minus obstacles and unknown, without slivers, in the pieces a
   photographer can reach.
The whole thing is written as GeoJSON (plan coordinates `[x, z]`) and extruded into an
OBJ mesh.

World frame (DESIGN.md): metres, +Y up, floor at y = 0, plan coordinates (x, z).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import shapely
import shapely.affinity
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from shapely.geometry import MultiPolygon, Polygon, mapping

from pipeline.navigation.occupancy import OccupancyGrid, OccupancyParams, carve, view_sectors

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
    # With the rays, an obstacle seen from one side only (its viewing directions agree,
    # `view_agree`) is extended away from its viewers over the cells no ray crossed lower
    # than `behind_drop_m` under its height (what its front hides), up to `behind_max_m`
    # behind it, the room's edge, or the first `behind_gap_cells` + 1 cells in a row that
    # a lower ray crossed. A cabinet whose top and front were seen reaches the wall behind
    # it this way; the 0.4 m of `thin_depth_m` is then the least depth of a thin face.
    # What it takes is opened by `behind_open_m` (0 keeps lanes of any width). 0: off.
    behind_max_m: float = 1.5
    behind_drop_m: float = 0.2
    behind_gap_cells: int = 1
    behind_open_m: float = 0.1
    # A cell counts as crossed lower once this many rays did: one ray is weak evidence
    # (log-odds -0.4, OctoMap's p = 0.4), and a single shallow ray under a table top
    # stopped the march at its front edge. varied-1..10 with 1 / 2 / 3: the least
    # coverage of an obstacle 0.326 / 0.418 / 0.469, 12 / 10 / 10 obstacles under 80%,
    # obstacle IoU 0.622 / 0.623 / 0.618, worst route 1.175 / 1.175 / 1.211.
    behind_min_passes: int = 2
    # Obstacle outlines grow by this much (m): points sample a surface, so the hull of the
    # samples lies inside the true outline by about the sample spacing.
    obstacle_margin_m: float = 0.0
    # The concave hull runs through the centres of the points' grid_m cells, which lie
    # within half a cell of the points on either side: the hull of the centres is the
    # points' hull to within half a cell (on average over where a face falls in its cell,
    # at it), and it grows by this many cells. 0.5 (to the cells' sides) made every
    # outline half a cell too fat: on varied-11..15, 2.1-3.3 m^2 of false obstacle a room
    # lay within 5 cm of true furniture while the points themselves lay within it; 0 gave
    # obstacle IoU 0.604 -> 0.624 (mean), the same crossings, coverage and worst routes.
    hull_pad_cells: float = 0.0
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
    # True: measured from the wall surface too (the outline moved in by the median depth
    # of the band's points), not only from the outline, which the outermost samples push
    # 0.1 m or more beyond the wall, so that points 0.05-0.15 m before the surface are wall.
    # Off: chosen on varied-11..15 (obstacle IoU 0.624 -> 0.666 mean, 0.560 -> 0.597
    # worst, coverage and crossings the same), it failed on the report rooms varied-16..20:
    # obstacle IoU 0.647 -> 0.667 (worst 0.577 -> 0.611), but varied-17's low cabinet
    # against a wall lost the top points that gave it depth (covered 0.87 -> 0.46).
    wall_band_at_surface: bool = False
    # Free-floor slivers narrower than twice this are removed (m): nobody walks there and
    # they come from gaps between an obstacle and the wall behind it.
    sliver_m: float = 0.1
    # Outlines are simplified with this tolerance (m) to keep the mesh small.
    simplify_m: float = 0.04
    # --- constants of the stages above, with their units ---
    # Ceiling search: the layer lies at least this far above the highest camera (m), in
    # bins of `ceiling_bin_m`, and holds at least `ceiling_min_share` of the points
    # (and `ceiling_min_points`); more than `ceiling_above_share` of its count lying
    # `ceiling_above_m` above it makes it a shelf top, not the ceiling.
    ceiling_above_camera_m: float = 0.3
    ceiling_bin_m: float = 0.05
    ceiling_min_share: float = 0.02
    ceiling_min_points: int = 50
    ceiling_above_m: float = 0.15
    ceiling_above_share: float = 0.1
    # Floor search: bins (m); the peak needs `floor_peak_ratio` x the median bin and
    # `floor_min_share` of the points.
    floor_bin_m: float = 0.02
    floor_peak_ratio: float = 3.0
    floor_min_share: float = 0.02
    # Room outline input: cells closer than `room_cell_neighbour_m` (m) form groups; a
    # group counts when it holds `room_group_min_points` map points. Wrong matches seen
    # through a wall lie beyond it in ones and twos (0.2-0.4% of the precise points of
    # varied-1..10, 0.3 m out or more); the hull through them cut 1-2 m^2 wedges out of
    # the floor beyond the wall. Counting each cell with 2 points or a neighbour, the
    # rooms' obstacle IoU was 0.608 (worst 0.505); with groups of 10 points, 0.622
    # (0.551), walkable IoU 0.948 -> 0.949 (worst 0.912 -> 0.910), no route crossing.
    room_cell_neighbour_m: float = 0.3
    room_group_min_points: int = 10
    # Room outline: gaps between the hull and its rectangle smaller than this are ignored
    # (m^2); wall support is sampled every `room_support_step_m` and counts within
    # `room_support_m` of a cell (m).
    room_gap_min_m2: float = 0.25
    room_support_step_m: float = 0.1
    room_support_m: float = 0.2
    # Smallest room (m^2): a smaller outline means the map is not metric.
    min_room_m2: float = 1.0
    # A cluster is dense when the median distance to its `trim_dense`-th neighbour is at
    # most this (m).
    trim_dense_m: float = 0.2
    # Box sides: sampled every `box_side_step_m`, lined where a point is within
    # `box_side_m` (m).
    box_side_step_m: float = 0.05
    box_side_m: float = 0.06
    # A face is extruded only when the cameras agree on its side: the mean of their unit
    # directions is at least `view_agree` long, and it is seen at least `thin_facing`
    # squarely (|cos| between the face normal and that direction).
    view_agree: float = 0.5
    thin_facing: float = 0.3
    # Surfaces smaller than this are dropped (m^2).
    surface_min_m2: float = 0.05
    # Walkable pieces without a camera on them are kept only when larger than this (m^2).
    reach_min_m2: float = 2.0
    # --- free space (stage 5, with the map's rays) ---
    occupancy: OccupancyParams = field(default_factory=OccupancyParams)
    # Rays are carved from points seen by at least this many photos within this error
    # (px): a wrong point's ray would carve through real things.
    ray_min_track: int = 3
    ray_max_error_px: float = 2.0
    # Points within this error (px) whose voxel the rays confirm count as evidence too:
    # table tops are seen at grazing angles and triangulated imprecisely.
    evidence_max_error_px: float = 4.0
    # ... for table-top surfaces only: in clusters they widened full-1's table groups
    # until two merged over the 0.9 m between them (worst route 1.12 against 1.08).
    imprecise_surfaces_only: bool = True
    # Unknown: cells no ray crossed below `unknown_below_m` and farther than
    # `unknown_camera_m` from every camera; pieces smaller than `unknown_min_m2` (after an
    # opening by `unknown_open_m`) are left to the rest of the plan.
    unknown_below_m: float = 2.0
    # ... nor looked across by a camera: its azimuth sectors of `view_sector_deg`, each
    # to the farthest point it saw there, empty ones from their neighbours within
    # `view_fill_sectors` sectors (the floor before a bare wall was looked at).
    view_sector_deg: float = 2.0
    view_fill_sectors: int = 5
    # Solid shadows (stage 7b): a solid thing standing on the floor stops every ray below
    # its top, while rays pass beside it low and over it high. For heights T from
    # `shadow_min_m` to `shadow_max_m` (every `shadow_step_m`), the cells no ray crossed
    # below T (opened by `shadow_open_cells` cells) form candidate footprints of
    # `shadow_min_m2`..`shadow_max_m2`; one is a solid when, in a ring
    # `shadow_ring_m` around it, at least `shadow_low_share` of the cells were crossed
    # `shadow_drop_m` lower (the rays went around it), it holds at least
    # `shadow_min_points` map points below T in voxels the rays left occupied
    # (within `shadow_support_m` of it: points on its faces lie on its edge; a gap in
    # coverage holds none), and it lies `shadow_wall_m` from the walls or, nearer, fills
    # `shadow_fill` of its rectangle and holds `shadow_wall_points_per_m` such points a
    # metre of its outline. Near a wall rays seldom go low, so an area nobody looked at
    # low is a candidate whether or not a solid stands there; the rays a solid stopped
    # ended on its faces. Measured on rendered rooms varied-1..10 (the accepted
    # footprints): the 11 that covered no true obstacle had 0.2-2.1 points a metre
    # (one 9.8, on 0.1 m^2), the true ones within 0.5 m of a wall 17.6 or more, those
    # 0.5-1 m away 74 and 264: 5 a metre within 1 m (from 0.5 m without the count) took
    # the rooms' obstacle IoU from 0.584 to 0.608 (worst 0.455 -> 0.505) and walkable
    # IoU from 0.941 to 0.948 (worst 0.884 -> 0.912), no route crossing either way.
    shadow_min_m: float = 0.4
    shadow_max_m: float = 1.8
    shadow_step_m: float = 0.1
    shadow_open_cells: int = 2
    shadow_min_m2: float = 0.1
    shadow_max_m2: float = 6.0
    shadow_ring_m: tuple[float, float] = (0.15, 0.35)
    shadow_drop_m: float = 0.2
    shadow_low_share: float = 0.6
    shadow_min_points: int = 3
    shadow_support_m: float = 0.1
    shadow_wall_m: float = 1.0
    shadow_wall_points_per_m: float = 5.0
    shadow_fill: float = 0.75
    # With the rays, make the room its outline's minimum rotated rectangle (a wall hidden
    # behind wall cases has no points, so the outline follows their fronts; what of the
    # rectangle no ray crossed would be unknown). Off: stray points outside the walls
    # made the rectangle too large; on the four tuning scenes walkable IoU fell by
    # 0.004-0.019 with it, and on full-1 a route case's start lay 1 m from any walkable
    # floor.
    room_rectangle: bool = False
    unknown_camera_m: float = 0.3
    unknown_min_m2: float = 0.25
    unknown_open_m: float = 0.1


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
    # The part of the room no camera saw (not walkable); empty without the map's rays.
    unknown: Polygon | MultiPolygon = field(default_factory=Polygon)
    # The floor this plan is of (0 = the lowest): every feature's `properties.level`.
    level: int = 0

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
        if not self.unknown.is_empty:
            feats.append(
                {
                    "type": "Feature",
                    "properties": {"kind": "unknown", "area_m2": round(self.unknown.area, 3)},
                    "geometry": mapping(self.unknown),
                }
            )
        for f in feats:
            f["properties"]["level"] = self.level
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
    lo = float(cam_y.max()) + p.ceiling_above_camera_m
    above = y[y > lo]
    if len(above) < p.ceiling_min_share * len(y) or len(above) < p.ceiling_min_points:
        return float("inf")
    bins = np.arange(lo, float(above.max()) + 2 * p.ceiling_bin_m, p.ceiling_bin_m)
    if len(bins) < 2:
        return float("inf")
    hist, edges = np.histogram(above, bins=bins)
    k = int(np.argmax(hist))
    if hist[k] < p.ceiling_min_share * len(y):
        return float("inf")
    # A ceiling is the top of the room: a dense layer with more points well above it is
    # the top of the shelves or of the wall posters (a cloud whose photos hardly look up:
    # the small scene's walk put its "ceiling" at 2.12 m of 3 m and removed a pillar).
    if (above > edges[k + 1] + p.ceiling_above_m).sum() > p.ceiling_above_share * hist[k]:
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
        if abs(facing) < p.thin_facing:  # seen edge-on: no side to extend to
            continue
        away = normal * np.sign(facing)
        slab = shapely.convex_hull(shapely.multipoints(np.vstack([c, c + away * p.thin_depth_m])))
        poly = _as_polygon(shapely.union_all([o.polygon, slab]).intersection(room))
        if isinstance(poly, Polygon) and not poly.is_empty:
            obstacles[k] = Obstacle(poly, o.height_m, o.n_points, o.view_dir)
            n += 1
    return n


def _extend_behind(obstacles: list, grid: OccupancyGrid, room: Polygon, p: FloorplanParams) -> int:
    """Stage 7a (with the rays): each obstacle seen from one side grows over what its front
    hides (FloorplanParams.behind_*). From every grid cell of its outline, a march away
    from its viewers takes the cells whose lowest ray passed at least its height less
    `behind_drop_m` above the floor; the march ends at the room's edge, at `behind_max_m`,
    or after more than `behind_gap_cells` cells in a row crossed lower. Heights are above
    the floor. Returns how many obstacles grew."""
    from scipy import ndimage as ndi

    op = grid.params
    c = op.cell_m
    nx, nz, nb = grid.shape
    gx, gz = grid.centres()
    X, Z = np.meshgrid(gx, gz, indexing="ij")
    inside = shapely.contains_xy(room, X, Z)
    lowest = grid.lowest_crossing_m(p.behind_min_passes)
    steps = int(np.ceil(p.behind_max_m / c))
    n = 0
    for k, o in enumerate(obstacles):
        if o.view_dir is None:
            continue
        away = np.asarray(o.view_dir, float)
        i0, j0, i1, j1 = np.floor(
            (np.array(o.polygon.bounds) - np.tile(grid.origin, 2)) / c
        ).astype(int)
        ii, jj = np.meshgrid(np.arange(max(i0, 0), min(i1 + 1, nx)),
                             np.arange(max(j0, 0), min(j1 + 1, nz)), indexing="ij")  # fmt: skip
        ii, jj = ii.ravel(), jj.ravel()
        own = shapely.contains_xy(o.polygon, gx[ii], gz[jj])
        if not own.any():
            continue
        start = np.column_stack([gx[ii[own]], gz[jj[own]]])
        hidden_at = o.height_m - p.behind_drop_m
        alive = np.ones(len(start), bool)
        misses = np.zeros(len(start), int)
        took = []
        for s in range(1, steps + 1):
            q = start + away * (s * c)
            ij = grid.cell_of(q)
            ok = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < nz)
            a, b = np.where(ok, ij[:, 0], 0), np.where(ok, ij[:, 1], 0)
            alive &= ok & inside[a, b]
            hidden = lowest[a, b] >= hidden_at - 1e-9
            misses = np.where(hidden, 0, misses + 1)
            alive &= misses <= p.behind_gap_cells
            if not alive.any():
                break
            took.append(np.column_stack([a, b])[alive & hidden])
        if not took or not sum(len(t) for t in took):
            continue
        cells = np.unique(np.vstack(took), axis=0)
        mask = np.zeros((nx, nz), bool)
        mask[cells[:, 0], cells[:, 1]] = True
        if p.behind_open_m > 0:
            # What a front hides is a solid as wide as the front: a lane of hidden cells
            # narrower than twice behind_open_m (a gap in the rays' coverage behind one
            # corner) is no part of it. Opened with the obstacle's own cells, kept where new.
            own_mask = np.zeros((nx, nz), bool)
            own_mask[ii[own], jj[own]] = True
            opened = ndi.binary_opening(own_mask | mask, structure=np.ones((3, 3), bool),
                                        iterations=int(round(p.behind_open_m / c)))  # fmt: skip
            mask &= opened
            if not mask.any():
                continue
        grown = mask_to_polygon(mask, grid.origin, c).buffer(c / 2, join_style="mitre")
        poly = _as_polygon(
            shapely.union_all([o.polygon, grown]).buffer(c, join_style="mitre")
            .buffer(-c, join_style="mitre").intersection(room)
        )  # fmt: skip
        if isinstance(poly, MultiPolygon):
            poly = _largest(poly)
        if isinstance(poly, Polygon) and not poly.is_empty and poly.area > o.polygon.area:
            obstacles[k] = Obstacle(poly.simplify(max(p.simplify_m, c)), o.height_m,
                                    o.n_points, o.view_dir)  # fmt: skip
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
                if not isinstance(hull, Polygon) or hull.area < p.surface_min_m2:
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
        step = p.box_side_step_m
        samples = a + np.outer(np.arange(step / 2, length, step) / length, b - a)
        cover.append(float((tree.query(samples)[0] <= p.box_side_m).mean()))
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
        if piece.is_empty or piece.area < p.room_gap_min_m2:
            continue
        inner = piece.boundary.difference(rect.exterior.buffer(p.room_support_step_m / 2))
        if inner.is_empty or inner.length <= 0:
            continue
        samples = shapely.get_coordinates(
            shapely.line_interpolate_point(
                inner, np.arange(0.0, inner.length, p.room_support_step_m)
            )
        )
        supported = tree.query_ball_point(samples, p.room_support_m, return_length=True) > 0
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
        near, bins=np.arange(-p.floor_search_m, p.floor_search_m + 1e-9, p.floor_bin_m)
    )
    k = int(np.argmax(hist))
    # A floor layer is a clear peak holding a fair share of the cloud; a photo map of
    # plain floor tiles has next to no floor points, and then y = 0 stands.
    if hist[k] < p.floor_peak_ratio * np.median(hist) or hist[k] < p.floor_min_share * len(y):
        return 0.0
    sel = near[(near >= edges[k] - p.floor_bin_m) & (near < edges[k + 1] + p.floor_bin_m)]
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


@dataclass
class Rays:
    """The map's observations: for each point its reprojection error (px) and track
    length, and one row per observation (`obs_point`, `obs_cam`: indices into the points
    and the cameras given to `build_floorplan`)."""

    error_px: np.ndarray
    track: np.ndarray
    obs_point: np.ndarray
    obs_cam: np.ndarray

    @classmethod
    def of(cls, obs) -> Rays:
        """From a `build.Observations` (or anything with the same fields)."""
        return cls(obs.error_px, obs.track, obs.obs_point, obs.obs_cam)

    def view_dirs(self, points: np.ndarray, cams: np.ndarray) -> np.ndarray:
        """Each point's mean plan direction from its cameras (N, 2; unit or zero)."""
        u = points[self.obs_point][:, [0, 2]] - cams[self.obs_cam][:, [0, 2]]
        u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
        out = np.zeros((len(points), 2))
        np.add.at(out, self.obs_point, u)
        n = np.bincount(self.obs_point, minlength=len(points))[:, None]
        out = out / np.maximum(n, 1)
        return out / (np.linalg.norm(out, axis=1, keepdims=True) + 1e-12)


# ---- stages ------------------------------------------------------------------------------


def select_cameras(points: np.ndarray, cams: np.ndarray, p: FloorplanParams) -> np.ndarray:
    """Stage 1: mask of the cameras within `camera_margin_m` of the cloud's 1-99
    percentile box. A photo registered with a wrong pose (a structure-less fallback can
    place one kilometres away) is no photographer."""
    lo, hi = np.percentile(points, 1, axis=0), np.percentile(points, 99, axis=0)
    return np.all((cams >= lo - p.camera_margin_m) & (cams <= hi + p.camera_margin_m), axis=1)


def clean_cloud(points: np.ndarray, cams: np.ndarray, p: FloorplanParams):
    """Stage 2: (inlier mask, far mask). Isolated points (`_remove_outliers`) and points
    farther than `max_view_m` in plan from every camera (wrong matches: some land
    hundreds of metres away, in groups the neighbour test keeps) are out."""
    keep = _remove_outliers(points, p)
    far = cKDTree(cams[:, [0, 2]]).query(points[:, [0, 2]])[0] > p.max_view_m
    return keep & ~far, far


def floor_and_ceiling(y: np.ndarray, cam_y: np.ndarray, p: FloorplanParams):
    """Stage 3: (floor height, ceiling height above the floor or +inf) from the heights of
    the inliers and of the cameras. Geo-referencing puts the floor near y = 0, but a few
    centimetres off would turn the whole floor into obstacles."""
    floor_y = _estimate_floor(y, p)
    return floor_y, _estimate_ceiling(y - floor_y, cam_y - floor_y, p)


def room_outline(xz: np.ndarray, cam_xz: np.ndarray, p: FloorplanParams) -> Polygon:
    """Stage 4: the room outline from every inlier (floor and ceiling too: they reach the
    walls where a plain wall has no features) and the cameras. Walls bound that set, so a
    tight concave hull follows them. Groups of cells holding fewer than
    `room_group_min_points` points are stray points outside the room."""
    cells, _, counts = _grid_cells(xz, p.room_grid_m)
    pairs = cKDTree(cells).query_pairs(p.room_cell_neighbour_m, output_type="ndarray")
    n = len(cells)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, group = connected_components(graph, directed=False)
    held = np.bincount(group, weights=counts)[group]
    room = _room_outline(np.vstack([cells[held >= p.room_group_min_points], cam_xz]), p)
    if room.is_empty or room.area < p.min_room_m2:
        raise FloorplanError(
            f"room outline is empty or smaller than {p.min_room_m2} m^2: is the map metric?"
        )
    return room


def free_space(
    points: np.ndarray, cams: np.ndarray, rays: Rays, room: Polygon, p: FloorplanParams
) -> tuple[OccupancyGrid, np.ndarray]:
    """Stage 5: (the carved grid, mask of the points it confirms). Heights are above the
    floor. Rays come from points seen `ray_min_track` times within `ray_max_error_px`
    that lie in the room (a point behind a wall is a wrong match, and its ray would carve
    through real things); hits are every point within `evidence_max_error_px` in the
    room. A point is confirmed when its voxel is occupied: hits outweigh passes."""
    xz = points[:, [0, 2]]
    in_room = shapely.contains_xy(room.buffer(p.wall_band_m), xz[:, 0], xz[:, 1])
    in_room &= points[:, 1] > -p.floor_height_m
    good = in_room & (rays.track >= p.ray_min_track) & (rays.error_px <= p.ray_max_error_px)
    loose = in_room & (rays.error_px <= p.evidence_max_error_px)
    index = np.cumsum(loose) - 1  # point -> row among the loose points
    sel = good[rays.obs_point] & np.isfinite(cams[rays.obs_cam]).all(axis=1)
    grid = carve(
        points[loose],
        cams,
        index[rays.obs_point[sel]],
        rays.obs_cam[sel],
        p.occupancy,
        bounds=room.buffer(p.occupancy.cell_m * 2).bounds,
    )
    confirmed = np.zeros(len(points), bool)
    occ = grid.occupied()
    ij = grid.cell_of(xz)
    band = np.floor((points[:, 1] - p.occupancy.min_height_m) / p.occupancy.band_m).astype(int)
    nx, nz, nb = grid.shape
    ok = loose & (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < nz)
    ok &= (band >= 0) & (band < nb)
    confirmed[ok] = occ[ij[ok, 0], ij[ok, 1], band[ok]]
    # Above the grid (higher than a person sweeps) nothing is carved: keep what the
    # other stages allow.
    confirmed |= loose & (band >= nb)
    return grid, confirmed


def obstacle_points(
    xz: np.ndarray,
    y: np.ndarray,
    among: np.ndarray,
    cam_xz: np.ndarray,
    room: Polygon,
    ceiling: float,
    p: FloorplanParams,
) -> tuple[np.ndarray, Polygon, dict]:
    """Stage 6: (mask of the points, of those in `among`, that may shape obstacles; the
    room moved in to the wall surface; counts). Floor points (below `floor_height_m`, and below
    `camera_floor_height_m` within `camera_clear_radius_m` of a camera: the
    photographer stood there), ceiling points, points above `max_obstacle_height_m`, wall
    points (within `wall_band_m` of the outline; with `wall_band_at_surface` also of the
    wall surface) and sparse ones (fewer than `min_neighbors` others within
    `density_radius_m` in plan) cannot."""
    floor = y < p.floor_height_m
    not_ceiling = y < ceiling - p.ceiling_margin_m
    near_cam = np.zeros(len(xz), bool)
    if len(xz):
        for idx in cKDTree(xz).query_ball_point(cam_xz, p.camera_clear_radius_m):
            near_cam[idx] = True
    near_cam &= y < p.camera_floor_height_m
    cand = among & not_ceiling & ~floor & ~near_cam & (y < p.max_obstacle_height_m)
    stats = {
        "floor_removed": int((among & (floor | near_cam)).sum()),
        "ceiling_removed": int((among & ~not_ceiling).sum()),
    }
    # Wall points define the room, not obstacles. The hull runs along the outermost wall
    # samples; the wall surface is where they are dense, so the outline moves in by the
    # median depth of the wall band.
    dist_to_ring = np.full(len(xz), np.inf)
    dist_to_ring[cand] = shapely.distance(room.exterior, shapely.points(xz[cand]))
    wall = cand & (dist_to_ring <= p.wall_band_m)
    wall_depth = float(np.median(dist_to_ring[wall])) if wall.any() else 0.0
    room = _largest(_as_polygon(room.buffer(-wall_depth, join_style="mitre")))
    if p.wall_band_at_surface and wall.any():
        near = cand & ~wall
        d_in = shapely.distance(room.exterior, shapely.points(xz[near]))
        wall[np.flatnonzero(near)[d_in <= p.wall_band_m]] = True
    cand &= ~wall
    stats["wall_points"] = int(wall.sum())
    stats["wall_inset_m"] = round(wall_depth, 3)
    idx = np.flatnonzero(cand)
    if len(idx):
        dense = _kth_neighbor_distance(cKDTree(xz[idx]), xz[idx], p.min_neighbors)
        sparse = idx[dense > p.density_radius_m]
        cand[sparse] = False
        stats["sparse_removed"] = int(len(sparse))
    return cand, room, stats


def cluster_obstacles(
    cxz: np.ndarray, cy: np.ndarray, cvd: np.ndarray | None, room: Polygon, p: FloorplanParams
) -> list[Obstacle]:
    """Stage 7: obstacles from the candidate points (plan xz, height above the floor,
    plan view direction or None): clusters with a gap of `cluster_gap_m` between
    `grid_m` cells, of at least `min_points` points, each outlined (`_outline`)."""
    obstacles: list[Obstacle] = []
    if len(cxz) < p.min_points:
        return obstacles
    centres, inverse, _ = _grid_cells(cxz, p.grid_m)
    # Cells, not points, are linked: a gap of `cluster_gap_m` between cell centres.
    pairs = cKDTree(centres).query_pairs(p.cluster_gap_m, output_type="ndarray")
    n = len(centres)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_comp, label = connected_components(graph, directed=False)
    point_label = label[inverse]
    pts_per = np.bincount(point_label, minlength=n_comp)
    for c in np.flatnonzero(pts_per >= p.min_points):
        sel = point_label == c
        poly = _outline(cxz[sel], cy[sel], room, p)
        if poly.is_empty or poly.area < 1e-3:
            continue
        h = float(np.percentile(cy[sel], 95))
        vd = None
        if cvd is not None:
            m = cvd[sel].mean(axis=0)
            if np.linalg.norm(m) > p.view_agree:  # the cameras agree on a side
                vd = tuple(float(v) for v in m / np.linalg.norm(m))
        for part in getattr(poly, "geoms", [poly]):
            obstacles.append(Obstacle(part, h, int(pts_per[c]), vd))
    return obstacles


def _outline(members: np.ndarray, heights: np.ndarray, room: Polygon, p: FloorplanParams):
    """The outline of one cluster of points (plan xz, heights above the floor)."""
    # A stray point (a wrong match) joined to a dense cluster would stretch its hull into
    # the aisle: in a dense cluster, points with fewer than `trim_min` others within
    # `trim_radius_m` go. A sparse cluster (a table top) keeps all.
    tree = cKDTree(members)
    if np.median(_kth_neighbor_distance(tree, members, p.trim_dense - 1)) <= p.trim_dense_m:
        members = members[_kth_neighbor_distance(tree, members, p.trim_min) <= p.trim_radius_m]
    cell_pts, _, _ = _grid_cells(members, p.grid_m)
    hull = shapely.concave_hull(shapely.multipoints(cell_pts), ratio=p.hull_ratio)
    pad = p.hull_pad_cells * p.grid_m  # cells are centres of grid_m squares
    if float(np.percentile(heights, 95)) <= p.low_hull_m:
        # Furniture: the points themselves, not their cells: a convex hull needs no
        # binning, and the half cell it would add lengthened full-1's worst route by 0.3%.
        hull = shapely.convex_hull(shapely.multipoints(members))
        pad = 0.0
        if p.box_side_cover > 0 and _is_box(hull, members, p):
            hull = hull.minimum_rotated_rectangle
    elif p.obstacle_hull_edge_m and len(cell_pts) >= 4:
        # A cluster that follows a wall (a row of cabinets, posters seen off the wall) is
        # long and thin: its full hull is a wedge across the floor. Hull edges up to
        # obstacle_hull_edge_m follow it; a closing by hull_close_m then fills the
        # notches such a hull cuts into a sparsely sampled table or chair.
        ratio = _edge_ratio(cell_pts, p.obstacle_hull_edge_m)
        if ratio is not None:
            hull = shapely.concave_hull(shapely.multipoints(cell_pts), ratio=ratio)
            if p.hull_close_m > 0:
                hull = hull.buffer(p.hull_close_m, quad_segs=4).buffer(-p.hull_close_m, quad_segs=4)
    poly = _as_polygon(hull.buffer(pad + p.obstacle_margin_m, quad_segs=2))
    return _as_polygon(poly.intersection(room)).simplify(p.simplify_m)


def solid_shadows(grid: OccupancyGrid, room: Polygon, p: FloorplanParams) -> list[Obstacle]:
    """Stage 7b: footprints of solid things from the rays alone (FloorplanParams.shadow_*):
    a plain cabinet or a chair seat has too few features to form a cluster, but no ray
    passes through it. Heights are above the floor."""
    from scipy import ndimage as ndi

    op = grid.params
    c = op.cell_m
    nx, nz, nb = grid.shape
    lowest = grid.lowest_crossing_m()
    # Support: points in voxels the rays did not carve (a stray in the open is crossed).
    kept_hits = np.where(grid.occupied(), grid.hits, 0)
    cum_hits = np.concatenate([np.zeros((nx, nz, 1), np.int64), np.cumsum(kept_hits, axis=2)], 2)
    floor_band = int(np.ceil(p.floor_height_m / op.band_m))
    gx, gz = grid.centres()
    X, Z = np.meshgrid(gx, gz, indexing="ij")
    inner = shapely.contains_xy(room.buffer(-p.wall_band_m), X, Z)
    inside = shapely.contains_xy(room, X, Z)
    r0, r1 = (int(round(v / c)) for v in p.shadow_ring_m)
    support_r = int(np.ceil(p.shadow_support_m / c))
    solid = np.zeros((nx, nz), bool)
    heights = np.zeros((nx, nz))
    # From the top down: a footprint found at a height stays; a lower height may add only
    # what is new (a lower cabinet beside a higher one), judged on its own, so that the
    # unseen wedge beside a tall shelf does not grow the shelf.
    for T in np.arange(p.shadow_max_m, p.shadow_min_m - 1e-9, -p.shadow_step_m):
        mask = (lowest >= T - 1e-9) & inner & ~solid
        if p.shadow_open_cells:
            mask = ndi.binary_opening(mask, iterations=p.shadow_open_cells)
        lab, n = ndi.label(mask)
        if n == 0:
            continue
        idx = np.arange(1, n + 1)
        area = ndi.sum(mask, lab, idx) * c * c
        near = ndi.grey_dilation(lab, size=(2 * r0 + 1, 2 * r0 + 1))
        far = ndi.grey_dilation(lab, size=(2 * r1 + 1, 2 * r1 + 1))
        ring = (near == 0) & (far > 0) & inside & ~solid
        low = ndi.mean((lowest <= T - p.shadow_drop_m).astype(float), far * ring, idx)
        k = min(nb, int(np.floor(T / op.band_m + 1e-9)) + 1)  # bands up to T (+ one)
        pts = cum_hits[:, :, k] - cum_hits[:, :, floor_band]
        # Points on its faces lie on the footprint's edge: count them 0.1 m around it.
        grown = ndi.grey_dilation(lab, size=(2 * support_r + 1, 2 * support_r + 1))
        support = ndi.sum(pts, grown, idx)
        edge = mask & ~ndi.binary_erosion(mask)
        perimeter = ndi.sum(edge, lab, idx) * c
        ok = (area >= p.shadow_min_m2) & (area <= p.shadow_max_m2)
        ok &= np.nan_to_num(low) >= p.shadow_low_share
        ok &= support >= p.shadow_min_points
        objs = ndi.find_objects(lab)
        for L in idx[ok]:
            sl = objs[L - 1]
            comp = lab[sl] == L
            ii, jj = np.nonzero(comp)
            mp = shapely.multipoints(np.column_stack([gx[ii + sl[0].start], gz[jj + sl[1].start]]))
            if p.shadow_wall_m < 0 or room.exterior.distance(mp) <= p.shadow_wall_m:
                rect = shapely.minimum_rotated_rectangle(mp).buffer(c / 2, join_style="mitre")
                if comp.sum() * c * c < p.shadow_fill * rect.area:
                    continue
                if support[L - 1] < p.shadow_wall_points_per_m * perimeter[L - 1]:
                    continue
            solid[sl] |= comp
            heights[sl] = np.where(comp, np.maximum(heights[sl], T), heights[sl])
    out = []
    lab, n = ndi.label(solid)
    for L, sl in enumerate(ndi.find_objects(lab), start=1):
        comp = lab[sl] == L
        sub = np.zeros((nx, nz), bool)
        sub[sl] = comp
        # A staircase of cells would give the route's visibility graph a corner every
        # cell: simplified by one cell, or its convex hull when that is nearly the same.
        poly = mask_to_polygon(sub, grid.origin, c).simplify(max(p.simplify_m, c))
        hull = poly.convex_hull
        if poly.area >= p.shadow_fill * hull.area:
            poly = hull
        poly = _as_polygon(poly.intersection(room))
        if poly.is_empty:
            continue
        h = float(heights[sl][comp].max())
        for part in getattr(poly, "geoms", [poly]):
            out.append(Obstacle(part, h, 0, None))
    return out


def unknown_area(
    grid: OccupancyGrid,
    room: Polygon,
    cam_xz: np.ndarray,
    p: FloorplanParams,
    looked: np.ndarray | None = None,
) -> Polygon | MultiPolygon:
    """Stage 8: the part of the room that no ray crossed below `unknown_below_m`, no
    camera looked across (`looked`, occupancy.view_sectors) and no camera stood on
    (within `unknown_camera_m`), in pieces of at least `unknown_min_m2` after an opening
    by `unknown_open_m`."""
    seen = grid.seen_below(p.unknown_below_m)
    if looked is not None:
        seen |= looked
    c = grid.params.cell_m
    r = int(np.ceil(p.unknown_camera_m / c))
    ij = grid.cell_of(cam_xz)
    nx, nz = seen.shape
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if (di * di + dj * dj) * c * c > p.unknown_camera_m**2:
                continue
            a, b = ij[:, 0] + di, ij[:, 1] + dj
            ok = (a >= 0) & (a < nx) & (b >= 0) & (b < nz)
            seen[a[ok], b[ok]] = True
    unseen = mask_to_polygon(~seen, grid.origin, c)
    unseen = _as_polygon(unseen.intersection(room))
    if p.unknown_open_m > 0:
        unseen = _as_polygon(
            unseen.buffer(-p.unknown_open_m, join_style="mitre").buffer(
                p.unknown_open_m, join_style="mitre"
            )
        )
    parts = [g for g in getattr(unseen, "geoms", [unseen]) if g.area >= p.unknown_min_m2]
    if not parts:
        return Polygon()
    # Cell staircases would give the route's visibility graph a corner every 5 cm.
    return _as_polygon(shapely.union_all(parts).intersection(room).simplify(p.simplify_m))


def mask_to_polygon(mask: np.ndarray, origin: np.ndarray, cell: float) -> Polygon | MultiPolygon:
    """The union of the True cells of a (nx, nz) grid as polygons: runs along z first,
    so that shapely unions thousands of strips instead of hundreds of thousands of cells."""
    nx, nz = mask.shape
    padded = np.zeros((nx, nz + 2), bool)
    padded[:, 1:-1] = mask
    d = np.diff(padded.astype(np.int8), axis=1)
    si, sj = np.nonzero(d == 1)  # run starts (column index into mask)
    ei, ej = np.nonzero(d == -1)  # run ends (exclusive)
    if len(si) == 0:
        return Polygon()
    # Unioned in whole cells, then placed: strips placed first meet along edges that
    # differ in the last bits, and their union fell apart into strips with gaps.
    strips = shapely.box(si, sj, si + 1, ej)
    merged = _as_polygon(shapely.union_all(strips))
    return shapely.affinity.affine_transform(merged, [cell, 0, 0, cell, origin[0], origin[1]])


def walkable_area(
    room: Polygon, blocked, unknown, cam_xz: np.ndarray, p: FloorplanParams
) -> Polygon | MultiPolygon:
    """Stage 9: the room minus obstacles and unknown; an opening by `sliver_m` removes
    slivers between obstacles and walls that nobody walks through; pieces without a
    camera are kept only when larger than `reach_min_m2` (tiny gaps behind furniture)."""
    walkable = _as_polygon(room.difference(blocked).difference(unknown))
    walkable = _as_polygon(
        walkable.buffer(-p.sliver_m, join_style="mitre").buffer(p.sliver_m, join_style="mitre")
    )
    walkable = _as_polygon(walkable.intersection(room).difference(blocked).difference(unknown))
    parts = list(getattr(walkable, "geoms", [walkable]))
    cam_pts = shapely.points(cam_xz)
    reach = [g for g in parts if shapely.intersects(g, cam_pts).any() or g.area > p.reach_min_m2]
    return shapely.union_all(reach) if reach else walkable


def build_floorplan(
    points: np.ndarray,
    camera_centers: np.ndarray,
    params: FloorplanParams | None = None,
    view_dirs: np.ndarray | None = None,
    rays: Rays | None = None,
    precise: np.ndarray | None = None,
) -> Floorplan:
    """Floor plan from world-frame points (N, 3) and camera centres (M, 3).

    `view_dirs` (N, 2), each point's mean viewing direction in plan, lets a face seen
    from one side stand for the solid behind it (FloorplanParams.thin_m). `rays` (the
    map's observations of these points) turns on free-space carving (stage 5) and the
    unknown area (stage 8); then `precise` (N,) marks the points precise enough to shape
    obstacles by themselves, and the others count only where the rays confirm them."""
    p = params or FloorplanParams()
    t0 = time.perf_counter()
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    cams = np.asarray(camera_centers, dtype=float).reshape(-1, 3)
    if len(points) < 100:
        raise FloorplanError(f"{len(points)} points: too few for a floor plan (need 100)")
    if len(cams) == 0:
        raise FloorplanError("no camera positions: the free space cannot be inferred")
    n = len(points)
    precise = np.ones(n, bool) if precise is None else np.asarray(precise, bool).reshape(n)
    if rays is not None and view_dirs is None:
        view_dirs = rays.view_dirs(points, cams)
    if view_dirs is not None:
        view_dirs = np.asarray(view_dirs, dtype=float).reshape(-1, 2)
        if len(view_dirs) != n:
            raise FloorplanError(f"{len(view_dirs)} view directions for {n} points")
    finite = np.isfinite(points).all(axis=1)
    stats: dict = {"points_in": int(finite.sum())}

    sane = select_cameras(points[finite], cams, p)  # 1
    stats["cameras_dropped"] = int((~sane).sum())
    if rays is not None:  # observations keep their camera indices: move the dropped away
        cams = np.where(sane[:, None], cams, np.nan)
    good_cams = cams[sane]
    if len(good_cams) == 0:
        raise FloorplanError("no camera position lies within the point cloud")
    # Stage 2 judges the precise points only: the imprecise ones wait for the rays.
    judged = finite & precise
    keep = np.zeros(n, bool)
    far = np.zeros(n, bool)
    keep[judged], far[judged] = clean_cloud(points[judged], good_cams, p)  # 2
    stats["far_removed"] = int(far.sum())
    far[finite & ~precise] = (
        cKDTree(good_cams[:, [0, 2]]).query(points[finite & ~precise][:, [0, 2]])[0] > p.max_view_m
    )
    stats["outliers_removed"] = int((judged & ~keep).sum())
    floor_y, ceiling = floor_and_ceiling(points[keep, 1], good_cams[:, 1], p)  # 3
    stats["floor_y_m"] = round(floor_y, 3)
    stats["ceiling_m"] = None if not np.isfinite(ceiling) else round(ceiling, 3)
    world = points - [0.0, floor_y, 0.0]  # heights above the floor from here on
    cams = cams - [0.0, floor_y, 0.0]
    good_cams = good_cams - [0.0, floor_y, 0.0]
    xz, y = world[:, [0, 2]], world[:, 1]
    cam_xz = good_cams[:, [0, 2]]
    if (keep & (y < ceiling - p.ceiling_margin_m) & (y >= p.floor_height_m)).sum() < 100:
        raise FloorplanError("almost every point is floor or ceiling: no walls or furniture")
    room = room_outline(xz[keep], cam_xz, p)  # 4
    if rays is not None and p.room_rectangle:
        room = shapely.orient_polygons(room.minimum_rotated_rectangle)
    stats["room_vertices"] = len(room.exterior.coords) - 1

    grid = None
    evidence = keep.copy()
    if rays is not None:  # 5
        t = time.perf_counter()
        ok = finite & np.isfinite(y)
        grid, confirmed = free_space(np.where(ok[:, None], world, 0.0), cams, rays, room, p)
        confirmed &= ok
        # Precise points the rays cross are strays; imprecise ones they confirm count.
        surface_evidence = confirmed & ((keep & precise) | ~precise) & ~far
        evidence = confirmed & keep & precise if p.imprecise_surfaces_only else surface_evidence
        stats["free_space"] = {
            "rays": grid.rays,
            "samples": grid.samples,
            "grid": list(grid.shape),
            "precise_carved": int((keep & precise & ~confirmed).sum()),
            "imprecise_confirmed": int((~precise & confirmed).sum()),
            "seconds": round(time.perf_counter() - t, 3),
        }
    cand, room_in, cand_stats = obstacle_points(xz, y, evidence, cam_xz, room, ceiling, p)  # 6
    stats.update(cand_stats)
    cvd = view_dirs[cand] if view_dirs is not None else None
    obstacles = cluster_obstacles(xz[cand], y[cand], cvd, room_in, p)  # 7
    stats["clusters"] = len(obstacles)
    if p.thin_depth_m > 0:
        stats["thin_extruded"] = _extrude_thin(obstacles, room_in, p)
    if grid is not None and p.behind_max_m > 0:  # 7a
        stats["extended_behind"] = _extend_behind(obstacles, grid, room_in, p)
    if p.surface_min_points > 0:  # after: a surface joined to a face makes it look deep
        surf = surface_evidence if rays is not None else finite & precise & ~far
        stats["surfaces"] = _add_surfaces(obstacles, world[surf], 0.0, room_in, p)
    if grid is not None and p.shadow_min_points > 0:  # 7b
        shadows = solid_shadows(grid, room_in, p)
        # A shadow inside an obstacle the points already outline adds only corners.
        found = shapely.union_all([o.polygon for o in obstacles]) if obstacles else Polygon()
        shadows = [o for o in shadows if o.polygon.difference(found).area > 0.1 * o.polygon.area]
        stats["shadows"] = len(shadows)
        obstacles += shadows
    blocked = shapely.union_all([o.polygon for o in obstacles]) if obstacles else Polygon()
    unknown = Polygon()
    if grid is not None:  # 8
        ok = np.isfinite(cams).all(axis=1)[rays.obs_cam]
        looked = view_sectors(cams, world, rays.obs_point[ok], rays.obs_cam[ok], grid,
                              p.view_sector_deg, p.view_fill_sectors, p.occupancy.stop_short_m)  # fmt: skip
        unknown = unknown_area(grid, room_in, cam_xz, p, looked)
        unknown = _as_polygon(unknown.difference(blocked))
    stats["unknown_m2"] = round(float(unknown.area), 3)
    walkable = walkable_area(room_in, blocked, unknown, cam_xz, p)  # 9
    stats["walkable_area_m2"] = round(float(walkable.area), 3)
    stats["build_s"] = round(time.perf_counter() - t0, 3)
    return Floorplan(room_in, obstacles, walkable, p, stats, unknown)


def write_geojson(fp: Floorplan, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(fp.to_geojson()))
    return path


def obstacles_obj(obstacles: list[tuple[Polygon, float] | tuple[Polygon, float, float]]) -> str:
    """Obstacle outlines extruded from their floor (a third item, metres; y = 0 without
    it) to their height above it, as Wavefront OBJ text.

    Side walls are quads; caps are the constrained Delaunay triangulation of the outline
    (GEOS, `triangulate.cap_triangles`), so concave outlines close. An outline GEOS cannot
    triangulate without new vertices (a repeated or collinear ring) keeps its sides only."""
    from pipeline.navigation.triangulate import cap_triangles

    lines = ["# indoornav obstacles: world frame, metres, +Y up"]
    base = 1
    for k, (poly, h, *floor) in enumerate(obstacles):
        y0 = floor[0] if floor else 0.0
        poly = shapely.orient_polygons(poly)
        ring = np.asarray(poly.exterior.coords)[:-1]
        n = len(ring)
        if n < 3:
            continue
        lines.append(f"o obstacle_{k}")
        for x, z in ring:
            lines.append(f"v {x:.4f} {y0:.4g} {z:.4f}")
        for x, z in ring:
            lines.append(f"v {x:.4f} {y0 + h:.4f} {z:.4f}")
        for i in range(n):
            j = (i + 1) % n
            a, b, c, d = base + i, base + j, base + n + j, base + n + i
            lines.append(f"f {a} {d} {c} {b}")
        try:
            caps = cap_triangles(ring)
        except ValueError:
            caps = np.zeros((0, 3), np.int64)
        for a, b, c in caps:
            lines.append(f"f {base + n + a} {base + n + c} {base + n + b}")
            lines.append(f"f {base + a} {base + b} {base + c}")
        base += 2 * n
    return "\n".join(lines) + "\n"
