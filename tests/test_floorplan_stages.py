"""The floor plan's stages (pipeline/navigation/floorplan.py), one by one, on small
synthetic inputs: hand-made points, cameras and rays, carved by the real voxel grid
(occupancy.py) and outlined by real shapely geometry. No rendered scene is needed.

World frame: metres, +Y up, floor at y = 0, plan coordinates (x, z).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box

from pipeline.navigation.floorplan import (
    FloorplanError,
    FloorplanParams,
    Obstacle,
    Rays,
    _extend_behind,
    clean_cloud,
    cluster_obstacles,
    floor_and_ceiling,
    free_space,
    mask_to_polygon,
    obstacle_points,
    room_outline,
    select_cameras,
    solid_shadows,
    unknown_area,
    walkable_area,
)
from pipeline.navigation.occupancy import OccupancyParams, carve, view_sectors

P = FloorplanParams()
OP = OccupancyParams()


def _iou(a, b) -> float:
    return a.intersection(b).area / a.union(b).area


def _wall_points(x0, z0, w, d, n=600, y=(0.1, 2.8), noise=0.01, seed=0) -> np.ndarray:
    """Points on the four walls of the room [x0, x0 + w] x [z0, z0 + d] (n per wall)."""
    rng = np.random.default_rng(seed)
    corners = [(x0, z0), (x0 + w, z0), (x0 + w, z0 + d), (x0, z0 + d)]
    out = []
    for a, b in zip(corners, corners[1:] + corners[:1], strict=True):
        t = rng.random(n)[:, None]
        xz = np.asarray(a) + t * (np.asarray(b) - np.asarray(a))
        out.append(np.column_stack([xz[:, 0], rng.uniform(*y, n), xz[:, 1]]))
    pts = np.vstack(out)
    return pts + rng.normal(0, noise, pts.shape)


def _cams(x0=0.0, z0=0.0) -> np.ndarray:
    return np.array([[x0 + x, 1.5, z0 + z] for x in (2.0, 5.0, 8.0) for z in (2.0, 4.0)])


# --- 1-4: cameras, cleaning, floor and ceiling, room outline -----------------------------


def test_select_cameras_drops_a_camera_kilometres_away():
    pts = _wall_points(0, 0, 10, 6)
    cams = np.vstack([_cams(), [[5000.0, 1.5, 0.0]], [[3.0, 1.6, -1500.0]]])
    sane = select_cameras(pts, cams, P)
    assert sane.tolist() == [True] * 6 + [False, False]
    # Just outside the walls (within camera_margin_m) is still a photographer.
    assert select_cameras(pts, np.array([[10.5, 1.5, 3.0]]), P).tolist() == [True]


def test_clean_cloud_drops_isolated_points_and_points_far_from_every_camera():
    rng = np.random.default_rng(1)
    walls = _wall_points(0, 0, 10, 6)
    isolated = np.array([[5.0, 1.2, 3.0]])  # nothing within outlier_radius_m
    # A tight group of wrong matches 50 m out: the neighbour test keeps it, distance does not.
    far_group = np.array([60.0, 1.0, 3.0]) + rng.normal(0, 0.05, (20, 3))
    pts = np.vstack([walls, isolated, far_group])
    keep, far = clean_cloud(pts, _cams(), P)
    n = len(walls)
    assert keep[:n].all() and not far[:n].any()
    assert not keep[n] and not far[n]  # out because it is isolated, not because it is far
    assert far[n + 1 :].all() and not keep[n + 1 :].any()


def _room_heights(seed=2, ceiling=True, top=3.0) -> np.ndarray:
    """Heights of a room's cloud: a floor layer, walls up to `top` and a ceiling layer."""
    rng = np.random.default_rng(seed)
    floor = rng.normal(0.0, 0.005, 3000)
    walls = rng.uniform(0.0, top, 6000)
    parts = [floor, walls]
    if ceiling:
        parts.append(rng.normal(3.0, 0.005, 3000))
    return np.concatenate(parts)


def test_floor_and_ceiling_layers():
    y = _room_heights() + 0.05  # the floor 5 cm above y = 0 after geo-referencing
    floor_y, ceiling = floor_and_ceiling(y, np.full(6, 1.55), P)
    assert floor_y == pytest.approx(0.05, abs=0.01)
    # The ceiling is returned above the floor: 3.0 - 0.05, to one 5 cm bin.
    assert ceiling == pytest.approx(2.95, abs=P.ceiling_bin_m)


def test_no_ceiling_when_the_photos_never_look_up():
    # Walls seen up to 2.2 m only, no ceiling layer: nothing is the ceiling.
    y = _room_heights(ceiling=False, top=2.2) + 0.05
    floor_y, ceiling = floor_and_ceiling(y, np.full(6, 1.55), P)
    assert floor_y == pytest.approx(0.05, abs=0.01)
    assert ceiling == np.inf
    # A dense layer of shelf tops at 2.1 m with wall points well above it is no ceiling.
    rng = np.random.default_rng(3)
    shelves = np.concatenate([y, rng.normal(2.15, 0.005, 1500), rng.uniform(2.4, 2.9, 1500)])
    assert floor_and_ceiling(shelves, np.full(6, 1.55), P)[1] == np.inf


@pytest.mark.parametrize("x0, z0", [(0.37, -0.23), (1.13, 2.71), (-3.93, 7.55)])
def test_room_outline_follows_the_walls(x0, z0):
    pts = _wall_points(x0, z0, 10, 6)
    room = room_outline(pts[:, [0, 2]], _cams(x0, z0)[:, [0, 2]], P)
    true = box(x0, z0, x0 + 10, z0 + 6)
    assert _iou(room, true) > 0.95  # measured 0.964, 0.991, 0.978
    # The outline runs through the centres of room_grid_m cells: within half a cell
    # (diagonally at a corner) of the wall.
    assert room.exterior.hausdorff_distance(true.exterior) <= 0.75 * P.room_grid_m


def test_room_outline_quantisation_on_a_cell_boundary():
    """Walls lying exactly on room_grid_m cell boundaries (a room at the origin) with a
    centimetre of noise straddle two cells, and the outline runs through the outer
    centres: half a cell (0.1 m) outside on every side, IoU 0.949 (measured). The next
    stage (obstacle_points) moves the outline in by the wall band's median depth."""
    pts = _wall_points(0, 0, 10, 6)
    room = room_outline(pts[:, [0, 2]], _cams()[:, [0, 2]], P)
    true = box(0, 0, 10, 6)
    assert room.contains(true.buffer(-0.05))
    assert _iou(room, true) == pytest.approx(60 / (10.2 * 6.2), abs=0.005)
    _, inset, _ = obstacle_points(pts[:, [0, 2]], pts[:, 1], np.ones(len(pts), bool),
                                  _cams()[:, [0, 2]], room, np.inf, P)  # fmt: skip
    assert _iou(inset, true) > 0.99  # measured 0.9998 (inset 0.10 m)


def test_room_outline_raises_when_tiny():
    pts = _wall_points(2, 2, 0.5, 0.5, n=100)
    with pytest.raises(FloorplanError, match="smaller than"):
        room_outline(pts[:, [0, 2]], np.array([[2.25, 2.25]]), P)


# --- 5: carving rays into the voxel grid -----------------------------------------------------

# The grid of these tests: origin (-1.05, -1.05), so cell centres lie at -1.025 + 0.05 k.
BOUNDS = (-1.0, -1.0, 4.0, 2.0)


def _voxel(grid, x, y, z):
    i, j = grid.cell_of([[x, z]])[0]
    return i, j, int(np.floor((y - grid.params.min_height_m) / grid.params.band_m))


def test_carve_passes_hits_and_stop_short():
    cam = np.array([[0.025, 1.05, 0.525]])  # on cell centres: samples fall inside cells
    point = np.array([[3.025, 1.05, 0.525]])
    g = carve(point, cam, [0], [0], OP, bounds=BOUNDS)
    assert g.rays == 1 and g.hits.sum() == 1
    # The point's own voxel has the hit and no pass; a voxel halfway has a pass.
    assert g.hits[_voxel(g, 3.025, 1.05, 0.525)] == 1
    assert g.passes[_voxel(g, 3.025, 1.05, 0.525)] == 0
    assert g.passes[_voxel(g, 1.525, 1.05, 0.525)] == 1
    # Every voxel from the camera to stop_short_m before the point is crossed once; none
    # after that, none off the ray's line.
    xs = np.arange(0.025, 3.03, 0.05)
    along = np.array([g.passes[_voxel(g, x, 1.05, 0.525)] for x in xs])
    end = 3.025 - OP.stop_short_m
    assert (along[xs < end - 1e-9] == 1).all()
    assert (along[xs > end + 1e-9] == 0).all()
    assert g.passes.sum() == along.sum()


def test_lowest_crossing_counts_the_rays_asked_for():
    """One level ray at 0.45 m and two at 1.05 m over the same cells: the lowest band
    crossed is 0.4 m by one ray, 1.0 m by two."""
    cams = np.array([[0.025, 0.45, 0.525], [0.025, 1.05, 0.525], [0.025, 1.05, 0.525]])
    pts = np.array([[3.025, 0.45, 0.525], [3.025, 1.05, 0.525]])
    g = carve(pts, cams, [0, 1, 1], [0, 1, 2], OP, bounds=BOUNDS)
    i, j = g.cell_of([[1.525, 0.525]])[0]
    assert g.lowest_crossing_m()[i, j] == pytest.approx(0.4)
    assert g.lowest_crossing_m(2)[i, j] == pytest.approx(1.0)
    assert g.lowest_crossing_m(3)[i, j] == pytest.approx(OP.max_height_m)


def test_carve_counts_one_pass_per_ray_and_voxel():
    cam, point = np.array([[0.025, 1.05, 0.525]]), np.array([[3.025, 1.05, 0.525]])
    fine = carve(point, cam, [0], [0], OccupancyParams(step_m=0.01), bounds=BOUNDS)
    assert fine.passes.max() == 1  # five samples in each voxel, one pass
    coarse = carve(point, cam, [0], [0], OccupancyParams(step_m=0.05), bounds=BOUNDS)
    assert fine.samples > 4 * coarse.samples
    three = carve(point, cam, [0, 0, 0], [0, 0, 0], OP, bounds=BOUNDS)
    assert three.passes[_voxel(three, 1.525, 1.05, 0.525)] == 3


def test_carve_clips_rays_to_the_height_range():
    cam = np.array([[0.025, 1.05, 0.525]])
    pts = np.array([[3.025, 2.8, 0.525], [3.025, -0.5, 0.525]])  # above and below the grid
    # Up 1.75 m over 3 m, it leaves max_height_m (2 m) 0.95 / 1.75 of the way; down
    # 1.55 m, it reaches the floor 1.05 / 1.55 of the way.
    for k, leaves_at in ((0, 0.025 + 3.0 * 0.95 / 1.75), (1, 0.025 + 3.0 * 1.05 / 1.55)):
        g = carve(pts, cam, [k], [0], OP, bounds=BOUNDS)
        assert g.hits.sum() == 0  # neither point lies within the kept heights
        i = np.nonzero(g.passes.sum(axis=(1, 2)))[0]
        x_last = g.origin[0] + (i.max() + 1) * OP.cell_m  # far edge of the last cell crossed
        # The ray stops where it leaves [min_height_m, max_height_m), well before its point.
        assert leaves_at - 2 * OP.cell_m <= x_last <= leaves_at + OP.cell_m, (k, x_last)
        bands = np.nonzero(g.passes.sum(axis=(0, 1)))[0]
        assert bands.min() >= 0 and bands.max() < g.shape[2]
        if k == 0:
            assert bands.max() == g.shape[2] - 1  # it did reach the top band
        else:
            assert bands.min() == 0


def test_carve_an_axis_aligned_ray_passes_every_voxel_it_crosses():
    cam, point = np.array([[0.0, 1.05, 0.52]]), np.array([[3.0, 1.05, 0.52]])
    g = carve(point, cam, [0], [0], OP, bounds=BOUNDS)
    end = 3.0 - OP.stop_short_m
    xs = np.arange(0.0, end - OP.cell_m, OP.cell_m) + OP.cell_m / 2  # cells before the stop
    missed = [round(x - 0.025, 2) for x in xs if g.passes[_voxel(g, x, 1.05, 0.52)] == 0]
    assert not missed, missed


def test_occupied_hits_against_passes():
    cam = np.array([[0.025, 1.05, 0.525]])
    stray, far = [1.525, 1.05, 0.525], [3.025, 1.05, 0.525]
    pts = np.array([stray, far])
    v = None
    for n_rays, occupied in ((0, True), (2, True), (3, False), (20, False)):
        # The stray's own hit against n rays to the point beyond it (log-odds 0.85 / -0.4).
        g = carve(pts, cam, [1] * n_rays, [0] * n_rays, OP, bounds=BOUNDS)
        v = _voxel(g, *stray)
        assert g.hits[v] == 1 and g.passes[v] == n_rays
        assert bool(g.occupied()[v]) is occupied, n_rays
    # A voxel with rays and no point is free, not occupied; one nothing reached is neither.
    assert not g.occupied()[_voxel(g, 0.525, 1.05, 0.525)]
    assert g.hits.sum() == 2 and g.occupied().sum() == 1  # only the far point's voxel


# --- 5: free space ---------------------------------------------------------------------------


def _wall_hit(c, d, w, dd):
    """Where the plan ray c + t d (t > 0) meets the walls of [0, w] x [0, dd]."""
    ts = []
    for axis, hi in ((0, w), (2, dd)):
        if abs(d[axis]) > 1e-9:
            for v in (0.0, hi):
                t = (v - c[axis]) / d[axis]
                q = c + t * d
                if t > 0 and -1e-6 <= q[0] <= w + 1e-6 and -1e-6 <= q[2] <= dd + 1e-6:
                    ts.append(t)
    return c + min(ts) * d


def test_free_space_confirms_wall_points_and_not_a_stray_in_the_open():
    W, D = 10.0, 6.0
    room = box(0, 0, W, D)
    stray = np.array([5.02, 1.05, 3.03])
    ang = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    cams = np.column_stack([stray[0] + 2 * np.cos(ang), np.full(12, 1.5),
                            stray[2] + 2 * np.sin(ang)])  # fmt: skip
    # Each camera sees the wall straight behind the stray (its ray crosses the stray's
    # voxel), and 200 other points on the south wall, which no ray crosses.
    behind = np.array([_wall_hit(c, stray - c, W, D) for c in cams])
    rng = np.random.default_rng(4)
    wall = np.column_stack([rng.uniform(0.3, W - 0.3, 200), rng.uniform(0.2, 2.5, 200),
                            np.zeros(200)])  # fmt: skip
    pts = np.vstack([stray[None], behind, wall])
    n = len(pts)
    obs = [(k, c) for k in range(n) for c in range(12) if k > 0 or c < 3]  # stray: 3 photos
    op, oc = np.array(obs).T
    track = np.bincount(op, minlength=n)
    rays = Rays(np.full(n, 0.5), track, op, oc)
    grid, confirmed = free_space(pts, cams, rays, room, P)
    v = _voxel(grid, *stray)
    assert grid.hits[v] == 1 and grid.passes[v] >= 6  # measured 9 of the 12 rays behind it
    assert not confirmed[0]
    assert confirmed[13:].all()
    # The same stray without the rays to the wall behind it: nothing contradicts it.
    keep = ~np.isin(op, np.arange(1, 13))
    alone = Rays(np.full(n, 0.5), track, op[keep], oc[keep])
    _, confirmed = free_space(pts, cams, alone, room, P)
    assert confirmed[0] and confirmed[13:].all()
    # A point seen within evidence_max_error_px counts as a hit; one beyond does not.
    err = np.full(n, 0.5)
    err[0] = P.evidence_max_error_px + 1
    _, confirmed = free_space(pts, cams, Rays(err, track, op[keep], oc[keep]), room, P)
    assert not confirmed[0]


# --- 6: obstacle points ----------------------------------------------------------------------


def _blob(rng, cx, cz, r, ylo, yhi, n):
    return np.column_stack([cx + rng.uniform(-r, r, n), rng.uniform(ylo, yhi, n),
                            cz + rng.uniform(-r, r, n)])  # fmt: skip


def test_obstacle_points_keeps_furniture_only():
    rng = np.random.default_rng(5)
    room = box(0, 0, 10, 6)
    cam_xz = np.array([[2.0, 2.0]])
    groups = {
        "floor": np.column_stack(
            [rng.uniform(1, 9, 300), rng.uniform(0, 0.07, 300), rng.uniform(1, 5, 300)]
        ),
        "under_camera": _blob(rng, 2.0, 2.0, 0.25, 0.1, 0.45, 40),  # a bag at the feet
        "wall_band": np.column_stack(
            [rng.uniform(0, 0.12, 100), rng.uniform(0.2, 2.3, 100), rng.uniform(0.5, 5.5, 100)]
        ),
        "too_high": _blob(rng, 7.0, 2.0, 0.3, 2.45, 2.7, 30),
        "ceiling": _blob(rng, 8.0, 2.0, 0.3, 2.8, 2.95, 30),
        "speck": np.array([[4.0, 1.0, 1.0]]),
        "not_evidence": _blob(rng, 3.5, 4.5, 0.3, 0.3, 1.0, 40),
        "table": _blob(rng, 6.0, 4.0, 0.4, 0.3, 0.8, 60),
        "bag_beside_camera": _blob(rng, 2.8, 2.0, 0.15, 0.1, 0.45, 30),  # 0.8 m away
    }
    pts = np.vstack(list(groups.values()))
    label = np.repeat(list(groups), [len(g) for g in groups.values()])
    among = label != "not_evidence"
    cand, room_in, stats = obstacle_points(pts[:, [0, 2]], pts[:, 1], among, cam_xz, room,
                                           3.0, P)  # fmt: skip
    got = {k: float(cand[label == k].mean()) for k in groups}
    assert got == {**dict.fromkeys(groups, 0.0), "table": 1.0, "bag_beside_camera": 1.0}
    assert stats["wall_points"] == 100 and stats["sparse_removed"] == 1
    # The room moves in to the wall surface: the median depth of the wall band (~6 cm).
    assert stats["wall_inset_m"] == pytest.approx(0.06, abs=0.015)
    assert room_in.within(room) and room.area - room_in.area == pytest.approx(
        2 * (10 + 6) * stats["wall_inset_m"], rel=0.05
    )


def test_obstacle_points_wall_band_from_the_wall_surface():
    """Stray samples 0.1 m beyond a wall push the outline out; the wall itself (x = 0 here)
    is where its samples are dense. With `wall_band_at_surface` (off by default) a
    poster's points scattered up to 0.14 m in front of the surface are wall, not
    furniture, and a cabinet 0.4 m deep against it still is; by default (the band from
    the outline alone) the relief beyond 0.15 m of the outline is furniture."""
    rng = np.random.default_rng(7)
    outline = box(-0.1, 0, 10, 6)  # the hull through the strays, 0.1 m outside the wall
    cam_xz = np.array([[5.0, 3.0]])
    groups = {
        "wall": np.column_stack(
            [rng.uniform(0.0, 0.02, 400), rng.uniform(0.2, 2.3, 400), rng.uniform(0.2, 5.8, 400)]
        ),
        "poster_relief": np.column_stack(
            [rng.uniform(0.06, 0.14, 60), rng.uniform(1.0, 1.6, 60), rng.uniform(2.0, 3.0, 60)]
        ),
        "cabinet_front": np.column_stack(
            [rng.uniform(0.38, 0.42, 80), rng.uniform(0.1, 0.9, 80), rng.uniform(4.0, 5.0, 80)]
        ),
    }
    pts = np.vstack(list(groups.values()))
    label = np.repeat(list(groups), [len(g) for g in groups.values()])
    among = np.ones(len(pts), bool)
    on = dataclasses.replace(P, wall_band_at_surface=True)
    cand, room_in, stats = obstacle_points(pts[:, [0, 2]], pts[:, 1], among, cam_xz, outline,
                                           3.0, on)  # fmt: skip
    got = {k: float(cand[label == k].mean()) for k in groups}
    assert got == {"wall": 0.0, "poster_relief": 0.0, "cabinet_front": 1.0}
    assert stats["wall_inset_m"] == pytest.approx(0.11, abs=0.02)  # moved in to the wall
    cand_def, _, _ = obstacle_points(pts[:, [0, 2]], pts[:, 1], among, cam_xz, outline, 3.0, P)
    assert cand_def[label == "poster_relief"].mean() > 0.2
    assert cand_def[label == "cabinet_front"].all() and not cand_def[label == "wall"].any()


# --- 7: clusters -----------------------------------------------------------------------------


def _rect_pts(rng, x0, z0, x1, z1, n):
    return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(z0, z1, n)])


def test_cluster_obstacles_splits_clusters_a_metre_apart():
    rng = np.random.default_rng(6)
    room = box(0, 0, 10, 6)
    a, b = box(2, 2, 3, 3), box(4, 2, 5, 3)
    xz = np.vstack([_rect_pts(rng, *a.bounds, 80), _rect_pts(rng, *b.bounds, 80)])
    y = rng.uniform(0.3, 1.0, len(xz))
    obs = cluster_obstacles(xz, y, None, room, P)
    assert len(obs) == 2
    for o, true in zip(sorted(obs, key=lambda o: o.polygon.centroid.x), (a, b), strict=True):
        assert _iou(o.polygon, true) > 0.8 and o.n_points == 80
        assert o.height_m == pytest.approx(np.percentile(y, 95), abs=0.05)
    # 0.4 m apart (less than cluster_gap_m): one obstacle.
    near = np.vstack([xz[:80], xz[80:] - [0.8, 0.0]])
    assert len(cluster_obstacles(near, y, None, room, P)) == 1  # 0.2 m apart
    # Fewer than min_points: noise, no obstacle.
    assert cluster_obstacles(xz[: P.min_points - 1], y[: P.min_points - 1], None, room, P) == []


def test_cluster_outline_of_a_tall_cluster_is_the_hull_of_its_points():
    """A shelf's points (taller than low_hull_m: the concave hull through 5 cm cell
    centres) fill its 2.0 x 0.4 m footprint. A cell centre lies within half a cell of its
    points, inside or outside the face depending on where the face falls in its cell: over
    faces at every offset the outline keeps to the points' footprint; grown by half a cell
    all round (`hull_pad_cells` 0.5, the rule before) it is about 11% too large."""
    rng = np.random.default_rng(8)
    room = box(0, 0, 10, 6)
    ratio = {0.0: [], 0.5: []}
    for off in np.arange(0.0, 0.05, 0.00625):  # the face at 8 positions within a cell
        shelf = box(3.0 + off, 2.0 + off, 5.0 + off, 2.4 + off)
        xz = _rect_pts(rng, *shelf.bounds, 2000)
        y = rng.uniform(0.1, 2.0, len(xz))
        for pad in ratio:
            (o,) = cluster_obstacles(xz, y, None, room, dataclasses.replace(P, hull_pad_cells=pad))
            ratio[pad].append(o.polygon.area / shelf.area)
            assert o.polygon.symmetric_difference(shelf).area < 0.25 * shelf.area
    assert np.mean(ratio[0.0]) == pytest.approx(1.0, abs=0.04)
    assert np.mean(ratio[0.5]) > 1.08


def test_cluster_obstacles_low_cluster_gets_its_convex_hull():
    rng = np.random.default_rng(7)
    room = box(0, 0, 10, 6)
    # A ring of points (chairs around a round table): low, so its convex hull.
    th = rng.uniform(0, 2 * np.pi, 200)
    r = 0.6 + rng.normal(0, 0.02, 200)
    ring = np.column_stack([5 + r * np.cos(th), 3 + r * np.sin(th)])
    (o,) = cluster_obstacles(ring, rng.uniform(0.3, 1.0, 200), None, room, P)
    hull = shapely.convex_hull(shapely.multipoints(ring))
    assert o.polygon.contains(Point(5, 3))
    assert o.polygon.symmetric_difference(hull).area < 0.05 * hull.area
    # A U of points with a 1.6 m notch: low, the notch is inside its outline (hull or the
    # rectangle of a box seen from two sides); as tall as a shelf, it follows the U.
    u = np.vstack([_rect_pts(rng, 3.0, 2.0, 3.3, 4.0, 150), _rect_pts(rng, 4.9, 2.0, 5.2, 4.0, 150),
                   _rect_pts(rng, 3.0, 2.0, 5.2, 2.3, 150)])  # fmt: skip
    notch = box(3.5, 2.8, 4.7, 4.0)
    (low,) = cluster_obstacles(u, rng.uniform(0.3, 1.0, len(u)), None, room, P)
    (tall,) = cluster_obstacles(u, rng.uniform(1.5, 2.2, len(u)), None, room, P)
    assert low.polygon.intersection(notch).area > 0.95 * notch.area  # measured 0.986
    assert tall.polygon.intersection(notch).area < 0.02 * notch.area  # measured 0
    assert low.height_m <= P.low_hull_m < tall.height_m


# --- 7b: solid shadows -----------------------------------------------------------------------

SOLID = (3.5, 3.6, 4.5, 4.4, 1.0)  # x0, z0, x1, z1, height: a plain 1 x 0.8 m cabinet


def _shadow_grid(with_box: bool, solid=SOLID, face_points: int = 60, centre=(4.0, 4.0), r=2.5):
    """An 8 x 8 m room seen by 16 cameras on a circle (radius `r` around `centre`):
    points on the walls, the floor and (with_box) `face_points` on each face of a solid
    box and its top, each seen by every camera whose segment to it the box does not
    block."""
    rng = np.random.default_rng(8)
    W = D = 8.0
    parts = [_wall_points(0, 0, W, D, n=400, y=(0.02, 2.8), noise=0.0, seed=8)]
    parts.append(np.column_stack([rng.uniform(0.1, W - 0.1, 1500), np.zeros(1500),
                                  rng.uniform(0.1, D - 0.1, 1500)]))  # fmt: skip
    x0, z0, x1, z1, h = solid
    if with_box:
        c = [(x0, z0), (x1, z0), (x1, z1), (x0, z1)]
        for a, b in zip(c, c[1:] + c[:1], strict=True):
            t = rng.random(face_points)[:, None]
            xz = np.asarray(a) + t * (np.asarray(b) - np.asarray(a))
            y = rng.uniform(0.02, h, face_points)
            parts.append(np.column_stack([xz[:, 0], y, xz[:, 1]]))
        parts.append(np.column_stack([rng.uniform(x0, x1, face_points), np.full(face_points, h),
                                      rng.uniform(z0, z1, face_points)]))  # fmt: skip
    pts = np.vstack(parts)
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    cams = np.column_stack([centre[0] + r * np.cos(ang), 1.5 + 0.1 * np.sin(3 * ang),
                            centre[1] + r * np.sin(ang)])  # fmt: skip
    lo, hi = np.array([x0, 0.0, z0]), np.array([x1, h, z1])
    op, oc = [], []
    for k, cam in enumerate(cams):
        seen = np.ones(len(pts), bool)
        if with_box:  # slab test: the segment enters the box before its end
            d = pts - cam
            with np.errstate(divide="ignore", invalid="ignore"):
                t0, t1 = (lo - cam) / d, (hi - cam) / d
            tmin = np.nanmax(np.minimum(t0, t1), axis=1)
            tmax = np.nanmin(np.maximum(t0, t1), axis=1)
            seen = ~((tmax >= np.maximum(tmin, 0)) & (tmin < 1 - 1e-3))
        op.append(np.flatnonzero(seen))
        oc.append(np.full(int(seen.sum()), k))
    room = box(0, 0, W, D)
    grid = carve(pts, cams, np.concatenate(op), np.concatenate(oc), P.occupancy,
                 bounds=room.buffer(0.1).bounds)  # fmt: skip
    return grid, room


def test_solid_shadows_find_a_plain_box_and_nothing_in_the_open():
    footprint = box(*SOLID[:2], *SOLID[2:4])
    grid, room = _shadow_grid(with_box=True)
    shadows = solid_shadows(grid, room, P)
    assert shadows, "no shadow found"
    found = shapely.union_all([o.polygon for o in shadows])
    assert _iou(found, footprint) > 0.6  # measured 0.945
    assert found.difference(footprint.buffer(0.1)).area < 0.05  # nothing elsewhere
    assert max(o.height_m for o in shadows) == pytest.approx(SOLID[4], abs=P.shadow_step_m)
    # The same room without the box: rays cross the middle low, no shadow anywhere.
    grid, room = _shadow_grid(with_box=False)
    i, j = grid.cell_of([[4.0, 4.0]])[0]
    assert grid.seen_below(0.4)[i, j]
    assert solid_shadows(grid, room, P) == []


def test_solid_shadows_near_a_wall_need_their_faces_seen():
    """Near a wall rays seldom go low, so a region no ray crossed low is found there
    whether or not a solid stands in it: the rays a solid stopped ended on its faces
    (FloorplanParams.shadow_wall_points_per_m). A box 0.6 m from the wall with its faces
    mapped is found; the same box with 2 points a face (the phantoms measured on the
    rendered rooms had 0.2-2 a metre of outline) is not, though the older rule (3 points
    in all) took it."""
    near = (0.6, 3.6, 1.4, 4.4, 1.0)
    assert near[0] < P.shadow_wall_m
    footprint = box(*near[:2], *near[2:4])

    def found(face_points, params=P):
        grid, room = _shadow_grid(True, near, face_points, centre=(4.5, 4.0), r=2.0)
        shadows = solid_shadows(grid, room, params)
        return shapely.union_all([o.polygon for o in shadows]) if shadows else Polygon()

    seen = found(60)
    # Covered, and what more is found lies between it and the wall (hidden low there too).
    assert seen.intersection(footprint).area > 0.8 * footprint.area
    assert seen.difference(box(0.0, 3.5, 1.5, 4.5)).area < 0.05
    assert found(2).intersection(footprint).area < 0.05
    loose = dataclasses.replace(P, shadow_wall_points_per_m=0.0)
    assert found(2, loose).intersection(footprint).area > 0.5 * footprint.area


def _slab_seen(pts, cam, lo, hi) -> np.ndarray:
    """Mask of the points whose segment from `cam` does not pass through the box lo..hi."""
    d = pts - cam
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - cam) / d, (hi - cam) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return ~((tmax >= np.maximum(tmin, 0)) & (tmin < 1 - 1e-3))


def test_extend_behind_takes_a_wall_cabinet_to_the_wall_and_not_along_it():
    """A plain cabinet against the west wall (0.5 m deep, 2 m long, 1 m tall) is seen from
    the room only: points on its front and the front edge of its top, and on the wall above
    it. Its cluster is the front strip; what the front hides is the rest of it."""
    rng = np.random.default_rng(11)
    W, D = 8.0, 6.0
    cab = (0.0, 2.0, 0.5, 4.0, 1.0)  # x0, z0, x1, z1, height
    x0, z0, x1, z1, h = cab
    parts = [_wall_points(0, 0, W, D, n=500, y=(0.02, 2.8), noise=0.0, seed=11)]
    west = parts[0]
    behind = (west[:, 0] < 0.01) & (west[:, 2] > z0) & (west[:, 2] < z1) & (west[:, 1] < h)
    parts[0] = west[~behind]  # the wall behind the cabinet is hidden below its top
    parts.append(np.column_stack([rng.uniform(0.1, W - 0.1, 1500), np.zeros(1500),
                                  rng.uniform(0.1, D - 0.1, 1500)]))  # fmt: skip
    floor = parts[-1]
    parts[-1] = floor[~((floor[:, 0] < x1) & (floor[:, 2] > z0) & (floor[:, 2] < z1))]
    front = np.column_stack([np.full(300, x1), rng.uniform(0.05, h, 300), rng.uniform(z0, z1, 300)])
    top = np.column_stack(
        [rng.uniform(x1 - 0.1, x1, 100), np.full(100, h), rng.uniform(z0, z1, 100)]
    )
    pts = np.vstack(parts + [front, top])
    cams = np.array([[x, 1.5, z] for x in (2.0, 4.0, 6.0) for z in (1.0, 3.0, 5.0)])
    lo, hi = np.array([x0, 0.0, z0]), np.array([x1 - 1e-3, h - 1e-3, z1])
    op, oc = [], []
    for k, cam in enumerate(cams):
        seen = np.flatnonzero(_slab_seen(pts, cam, lo, hi))
        op.append(seen)
        oc.append(np.full(len(seen), k))
    room = box(0, 0, W, D)
    grid = carve(pts, cams, np.concatenate(op), np.concatenate(oc), P.occupancy,
                 bounds=room.buffer(0.1).bounds)  # fmt: skip
    strip = box(x1 - 0.1, z0, x1, z1)
    obstacles = [Obstacle(strip, h, 400, (-1.0, 0.0))]
    assert _extend_behind(obstacles, grid, room, P) == 1
    footprint = box(x0, z0, x1, z1)
    grown = obstacles[0].polygon
    assert grown.intersection(footprint).area > 0.9 * footprint.area
    assert grown.difference(footprint.buffer(0.1)).area < 0.05  # not along the wall
    # Seen from both sides (no agreed viewing direction), nothing is assumed behind it.
    both = [Obstacle(strip, h, 400, None)]
    assert _extend_behind(both, grid, room, P) == 0 and both[0].polygon.equals(strip)
    # An obstacle in the open seen from one side: the rays crossed low behind it.
    post = box(4.9, 2.9, 5.0, 3.1)
    alone = [Obstacle(post, 1.0, 50, (1.0, 0.0))]
    _extend_behind(alone, grid, room, P)
    assert alone[0].polygon.difference(post).area < 0.05


# --- 8-9: unknown area, cell masks, walkable area --------------------------------------------


def test_mask_to_polygon_area_is_cells_times_cell_area():
    rng = np.random.default_rng(9)
    mask = rng.random((40, 30)) < 0.35
    origin, cell = np.array([1.0, -2.0]), 0.05
    poly = mask_to_polygon(mask, origin, cell)
    assert poly.is_valid
    assert poly.area == pytest.approx(mask.sum() * cell**2, rel=1e-9)
    i, j = np.indices(mask.shape)
    cx, cz = origin[0] + (i + 0.5) * cell, origin[1] + (j + 0.5) * cell
    assert (shapely.contains_xy(poly, cx, cz) == mask).all()
    assert mask_to_polygon(np.zeros((5, 5), bool), origin, cell).is_empty
    # A block with one hole, at an origin and cell no float holds exactly: one polygon
    # with one hole, not strips (placed before the union, their edges missed by 1e-17).
    block = np.zeros((40, 40), bool)
    block[5:20, 3:30] = True
    block[12, 10] = False
    poly = mask_to_polygon(block, np.array([-0.07712345, -0.1960415711834996]), cell)
    assert poly.geom_type == "Polygon" and len(poly.interiors) == 1


def _west_half_grid():
    """A 10 x 6 m room whose walls and floor are seen only west of x = 5, by four cameras
    there, plus a fifth camera in the east half that made no observation."""
    rng = np.random.default_rng(10)
    n = 300
    pts = np.vstack([
        np.column_stack([rng.uniform(0, 5, n), rng.uniform(0.1, 2.5, n), np.zeros(n)]),
        np.column_stack([rng.uniform(0, 5, n), rng.uniform(0.1, 2.5, n), np.full(n, 6.0)]),
        np.column_stack([np.zeros(n), rng.uniform(0.1, 2.5, n), rng.uniform(0, 6, n)]),
        np.column_stack([rng.uniform(0.2, 4.8, n), np.zeros(n), rng.uniform(0.2, 5.8, n)]),
    ])  # fmt: skip
    cams = np.array([[x, 1.5, z] for x in (1.5, 3.0) for z in (1.5, 4.5)] + [[8.5, 1.5, 3.0]])
    op, oc = np.repeat(np.arange(len(pts)), 4), np.tile(np.arange(4), len(pts))
    room = box(0, 0, 10, 6)
    grid = carve(pts, cams, op, oc, P.occupancy, bounds=room.buffer(0.1).bounds)
    return grid, room, pts, cams, op, oc


def test_unknown_area_is_where_no_ray_went_and_no_camera_stood():
    grid, room, pts, cams, op, oc = _west_half_grid()
    unknown = unknown_area(grid, room, cams[:, [0, 2]], P)
    east = box(7, 0, 10, 6)
    assert unknown.intersection(east).area > 0.9 * east.area  # measured 0.951
    assert unknown.intersection(box(0, 0, 4, 6)).area == 0  # the seen half
    # Where the fifth camera stood is never unknown: unknown_camera_m around its cell
    # (less a cell and simplify_m around the camera itself).
    disc = Point(8.5, 3.0).buffer(P.unknown_camera_m - OP.cell_m - P.simplify_m)
    assert unknown.intersection(disc).area == 0
    assert unknown.intersection(Point(8.5, 3.0).buffer(0.6)).area > 0.5  # but around it
    # The cameras looked only at the walls and floor west of x = 5: their view sectors
    # add nothing east of it (measured: 0.025 m^2 less unknown, all west of x = 4.9).
    looked = view_sectors(cams, pts, op, oc, grid)
    with_looked = unknown_area(grid, room, cams[:, [0, 2]], P, looked)
    # (Both outlines are simplified by simplify_m, each on its own: an edge may move by
    # that much.)
    assert with_looked.within(unknown.buffer(P.simplify_m))
    assert unknown.difference(with_looked).area < 0.05
    assert with_looked.intersection(east).area == pytest.approx(unknown.intersection(east).area)
    # Pieces smaller than unknown_min_m2 are left to the rest of the plan.
    big = FloorplanParams(unknown_min_m2=100.0)
    assert unknown_area(grid, room, cams[:, [0, 2]], big).is_empty


def test_walkable_area_drops_small_pieces_without_cameras():
    room = box(0, 0, 10, 6)
    # A long shelf along the north wall with partitions behind it cuts off four pockets.
    blocked = shapely.union_all([box(0, 4.8, 10, 5.0), box(1, 5.0, 1.2, 6), box(5, 5.0, 5.2, 6),
                                 box(9, 5.0, 9.2, 6)])  # fmt: skip
    cams = np.array([[3.0, 2.0], [0.5, 5.5]])
    pockets = {
        "small, with a camera": (box(0, 5, 1, 6), 1.0),
        "larger than reach_min_m2": (box(1.2, 5, 5, 6), 3.8),
        "small, no camera": (box(9.2, 5, 10, 6), 0.0),
        "the room": (box(0, 0, 10, 4.8), 48.0),
    }
    unknown = box(7, 0, 10, 3)
    w = walkable_area(room, blocked, unknown, cams, P)
    got = {k: round(w.intersection(g).area, 6) for k, (g, _) in pockets.items()}
    want = {k: a - (9.0 if k == "the room" else 0.0) for k, (_, a) in pockets.items()}
    assert got == pytest.approx(want, abs=1e-6)
    assert w.intersection(unknown).area == 0 and w.intersection(blocked).area == 0
    # No camera anywhere: every piece larger than reach_min_m2 stays, the small ones go.
    w = walkable_area(room, blocked, Polygon(), np.array([[50.0, 50.0]]), P)
    assert w.intersection(pockets["small, with a camera"][0]).area == 0
    assert w.area == pytest.approx(48.0 + 3.8 + 3.8, abs=1e-6)
