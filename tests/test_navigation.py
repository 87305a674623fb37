"""Navigation: floor plan, mesh, routes, instructions, projection, minimap, CLI exports.

Geometry tests run on the small rendered scene's ground truth (boxes sampled into a noisy
cloud with outliers); the reconstructed-cloud figures are in bench/bench_navigation.py.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from PIL import Image
from shapely.geometry import box

from pipeline.geometry import Pose, look_pose
from pipeline.navigation.build import build_navigation
from pipeline.navigation.floorplan import (
    FloorplanError,
    FloorplanParams,
    build_floorplan,
    obstacles_obj,
)
from pipeline.navigation.instructions import make_instructions, signed_turn_deg, turning_points
from pipeline.navigation.meshfile import (
    NavMesh,
    NavMeshFormatError,
    load_floorplan_geojson,
    load_navmesh,
    save_navmesh,
)
from pipeline.navigation.navmesh import NavMeshBuildError, NavMeshParams, build_navmesh
from pipeline.navigation.pois import PoiError, check_poi, scene_pois
from pipeline.navigation.projection import Camera, draw_path, project_polyline
from pipeline.navigation.route import RouteError, Router
from pipeline.navigation.service import Navigation, photos_from_dir
from pipeline.navigation.synthetic import sample_boxes
from pipeline.navigation.views import views_from_poses
from pipeline.shortest_path import VisibilityGraph, free_space


@pytest.fixture(scope="module")
def nav_truth(small_scene):
    """The small scene's ground truth: boxes, floor plan, routes, poses, camera."""
    gt = small_scene / "ground_truth"
    scene = json.loads((gt / "scene.json").read_text())
    images = json.loads((gt / "images.json").read_text())
    c = scene["camera"]
    return {
        "dir": small_scene,
        "boxes": json.loads((gt / "boxes.json").read_text()),
        "floorplan": load_floorplan_geojson(gt / "floorplan.geojson"),
        "routes": json.loads((gt / "routes.json").read_text()),
        "images": images,
        "centers": np.array([i["position"] for i in images]),
        "camera": Camera(c["model"], c["width"], c["height"], tuple(c["params"])),
        "room": (scene["room"]["width_m"], scene["room"]["height_m"], scene["room"]["depth_m"]),
    }


@pytest.fixture(scope="module")
def nav_cloud(nav_truth):
    return sample_boxes(nav_truth["boxes"], 60_000, noise_m=0.015, outlier_ratio=0.002,
                        room=nav_truth["room"], seed=3)  # fmt: skip


@pytest.fixture(scope="module")
def nav_bundle(nav_truth, nav_cloud, tmp_path_factory) -> Path:
    """A bundle directory with navigation built from the sampled cloud and true poses."""
    t = nav_truth
    poses = [Pose.from_json(i["cam_from_world"]) for i in t["images"]]
    views = views_from_poses(
        [i["name"] for i in t["images"]],
        np.array([p.R for p in poses]),
        np.array([p.t for p in poses]),
        t["camera"],
        nav_cloud[::10],
    )
    _, _, walk = t["floorplan"]
    pois = scene_pois(t["boxes"], walk, t["centers"][0, [0, 2]])
    out = tmp_path_factory.mktemp("navbundle")
    report = build_navigation(out, points=nav_cloud, camera_centers=t["centers"], views=views,
                              pois=pois)  # fmt: skip
    assert report["available"] and report["navmesh"]["n_triangles"] > 0
    return out


# --- floor plan -------------------------------------------------------------------------------


def test_floorplan_matches_true_plan(nav_truth, nav_cloud):
    boundary, obstacles, walk = nav_truth["floorplan"]
    fp = build_floorplan(nav_cloud, nav_truth["centers"])
    inter = fp.walkable.intersection(walk).area
    iou = inter / fp.walkable.union(walk).area
    precision = inter / fp.walkable.area
    true_obst = boundary.difference(walk)
    our_obst = fp.boundary.difference(fp.walkable)
    obst_iou = our_obst.intersection(true_obst).area / our_obst.union(true_obst).area
    assert iou >= 0.90, fp.stats
    assert precision >= 0.97
    assert obst_iou >= 0.5
    # Every true obstacle is found (covered by our obstacles by at least half its area).
    for ob, _ in obstacles:
        assert our_obst.intersection(ob).area >= 0.5 * ob.area
    gj = fp.to_geojson()
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert kinds.count("boundary") == 1 and kinds.count("walkable") == 1
    assert all(
        f["properties"]["height_m"] > 0.3
        for f in gj["features"]
        if f["properties"]["kind"] == "obstacle"
    )
    obj = obstacles_obj([(o.polygon, o.height_m) for o in fp.obstacles])
    assert obj.count("\nf ") > 4 * len(fp.obstacles)


def test_sparse_table_top_is_an_obstacle():
    """A table seen as 6 scattered top points (0.6-0.8 m apart, farther than the cluster gap
    and the outlier radius) blocks the area they span; without the surface rule it is
    walkable."""
    rng = np.random.default_rng(3)
    walls = []
    for x0, z0, x1, z1 in [(0, 0, 8, 0), (0, 6, 8, 6), (0, 0, 0, 6), (8, 0, 8, 6)]:
        t = rng.random(400)
        walls.append(np.column_stack([x0 + (x1 - x0) * t, 0.2 + 2.0 * rng.random(400),
                                      z0 + (z1 - z0) * t]))  # fmt: skip
    top = np.array([[3.05, 0.74, 2.55], [3.7, 0.73, 2.6], [4.4, 0.74, 2.5], [3.1, 0.75, 3.25],
                    [4.0, 0.74, 3.4], [4.45, 0.73, 3.2]])  # fmt: skip
    points = np.vstack(walls + [top])
    cams = np.array([[x, 1.6, z] for x in (1.0, 2.0, 6.0, 7.0) for z in (1.0, 3.0, 5.0)])
    table = shapely.convex_hull(shapely.multipoints(top[:, [0, 2]]))
    fp = build_floorplan(points, cams)
    assert fp.stats["surfaces"] >= 1
    assert fp.walkable.intersection(table).area < 0.02 * table.area, fp.stats
    assert fp.walkable.intersection(box(1.0, 1.0, 2.5, 5.0)).area > 0.99 * 6.0
    off = build_floorplan(points, cams, FloorplanParams(surface_min_points=0))
    assert off.walkable.intersection(table).area > 0.9 * table.area
    # A face (points at every height, as on a chair back) is no surface.
    face = np.array([[5.5, h, z] for h in np.arange(0.3, 1.2, 0.05) for z in (2.0, 2.6, 3.2)])
    fp = build_floorplan(np.vstack(walls + [face]), cams)
    assert fp.stats["surfaces"] == 0


def test_floorplan_rejects_bad_clouds(nav_truth):
    with pytest.raises(FloorplanError, match="too few"):
        build_floorplan(np.zeros((10, 3)), nav_truth["centers"])
    with pytest.raises(FloorplanError, match="camera"):
        build_floorplan(np.random.default_rng(0).random((500, 3)), np.zeros((0, 3)))


# --- mesh and routes --------------------------------------------------------------------------


def _random_free_points(free, n, seed=0):
    rng = np.random.default_rng(seed)
    minx, minz, maxx, maxz = free.bounds
    out = []
    while len(out) < n:
        q = rng.uniform([minx, minz], [maxx, maxz])
        if free.contains(shapely.Point(q)):
            out.append(q)
    return np.array(out)


def test_routes_are_exact_shortest_paths(nav_truth):
    boundary, obstacles, walk = nav_truth["floorplan"]
    mesh = build_navmesh(walk)
    free = shapely.from_wkb(mesh.free_wkb)
    reference = VisibilityGraph.build(free)
    router, funnel = Router(mesh), Router(mesh, "funnel")
    pts = _random_free_points(free, 60)
    inside = free.buffer(1e-5)
    for a, b in zip(pts[::2], pts[1::2], strict=True):
        best, _ = reference.shortest(a, b)
        r = router.route(a, b)
        assert r.length_m == pytest.approx(best, rel=1e-9, abs=1e-9)
        assert inside.covers(shapely.LineString(r.plan))
        f = funnel.route(a, b)
        assert best - 1e-9 <= f.length_m <= 1.10 * best
        assert inside.covers(shapely.LineString(f.plan))


def test_ground_truth_route_cases(nav_truth):
    """On the true plan: the scene's optimal lengths and no contact with a true obstacle."""
    _, obstacles, walk = nav_truth["floorplan"]
    router = Router(build_navmesh(walk))
    shrunk = shapely.union_all([o.buffer(-0.05) for o, _ in obstacles])
    for case in nav_truth["routes"]:
        r = router.route(case["from"], case["to"])
        assert not r.partial
        # Our corners are rounded with 8 segments per quarter circle and simplified by 1 cm,
        # the truth's with 16: a few millimetres either way.
        assert case["length_m"] * 0.995 <= r.length_m <= case["length_m"] * 1.002, case["id"]
        assert not shapely.LineString(r.plan).intersects(shrunk), case["id"]


def test_snapping_errors_and_partial_routes():
    room = box(0, 0, 10, 5)
    wall = box(4.8, -1, 5.2, 6)  # cuts the room in two
    walk = room.difference(wall)
    router = Router(build_navmesh(walk, NavMeshParams(agent_radius_m=0.25)))
    # Inside the agent-radius band along a wall: moved onto the free floor.
    r = router.route([0.1, 0, 2.5], [3.0, 0, 2.5])
    assert r.snapped_m["from"] == pytest.approx(0.15, abs=1e-3)
    assert r.length_m == pytest.approx(2.75, abs=1e-3)
    with pytest.raises(RouteError, match="from the nearest walkable floor"):
        router.route([-3.0, 0, 2.5], [3.0, 0, 2.5])
    # The other half of the room cannot be reached: a partial route to the nearest point.
    r = router.route([1.0, 0, 2.5], [8.0, 0, 2.5])
    assert r.partial and "not reachable" in r.reason
    assert r.path[-1][0] == pytest.approx(4.8 - 0.25, abs=1e-3)
    fr = Router(router.mesh, "funnel").route([1.0, 0, 2.5], [8.0, 0, 2.5])
    assert fr.partial and fr.path[-1][0] == pytest.approx(4.55, abs=1e-3)


def test_navmesh_file_is_versioned(tmp_path):
    mesh = build_navmesh(box(0, 0, 6, 4).difference(box(2, 1, 3, 3)))
    path = save_navmesh(mesh, tmp_path / "navmesh.npz")
    back = load_navmesh(path)
    assert np.array_equal(back.triangles, mesh.triangles)
    assert np.array_equal(back.neighbors, mesh.neighbors)
    a, b = (
        Router(mesh).route([0.5, 0, 2], [5.5, 0, 2]),
        Router(back).route([0.5, 0, 2], [5.5, 0, 2]),
    )
    assert a.path == b.path
    raw = dict(np.load(path, allow_pickle=False))
    raw["version"] = np.array(99)
    buf = io.BytesIO()
    np.savez(buf, **raw)
    with pytest.raises(NavMeshFormatError, match="version 99"):
        NavMesh.from_bytes(buf.getvalue())
    with pytest.raises(NavMeshFormatError):
        NavMesh.from_bytes(b"not a mesh")
    with pytest.raises(NavMeshBuildError):
        build_navmesh(box(0, 0, 0.4, 0.4))


# --- instructions -----------------------------------------------------------------------------


def test_turn_directions_follow_the_world_frame():
    # Facing +x with +Y up, the walker's left is -z (left = up x forward).
    assert signed_turn_deg((1, 0), (0, -1)) == pytest.approx(-90)
    path = np.array([[0, 0], [4, 0], [4, -3], [4.2, -6], [1, -6]], float)
    ins = make_instructions(path, heading_deg=90.0, destination="Desk")
    # The 4 degree bend at (4, -3) is not a turning point.
    assert [i.action for i in ins] == ["left", "left", "left", "arrive"]
    assert ins[0].action == "left" and ins[0].distance_m == pytest.approx(4.0)
    assert ins[-1].action == "arrive" and "Desk" in ins[-1].text
    # A rounded corner (many vertices a few cm apart) is one turn, not many.
    arc = [[5 + 0.3 * math.sin(a), 0.3 - 0.3 * math.cos(a)] for a in np.linspace(0, math.pi / 2, 9)]
    path = np.array([[0, 0], *arc, [5.3, 5]], float)
    turns = turning_points(path)
    assert len(turns) == 1 and turns[0][1] == pytest.approx(90, abs=1)
    ins = make_instructions(path)
    assert [i.action for i in ins] == ["start", "right", "arrive"]
    assert sum(i.distance_m for i in ins) == pytest.approx(
        float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
    )


# --- projection -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "model,params",
    [
        ("SIMPLE_RADIAL", [628.0, 400.0, 300.0, -0.03]),
        ("OPENCV", [500.0, 510.0, 321.0, 239.0, -0.08, 0.01, 0.001, -0.002]),
        ("PINHOLE", [500.0, 505.0, 320.0, 240.0]),
    ],
)
def test_projection_matches_colmap(model, params):
    import pycolmap

    cam = Camera(model, 800, 600, tuple(params))
    ref = pycolmap.Camera(model=model, width=800, height=600, params=params)
    rng = np.random.default_rng(1)
    pts = np.c_[rng.uniform(-1, 1, (200, 2)), rng.uniform(1, 6, 200)]
    uv, ok = cam.img_from_cam(pts)
    assert ok.all()
    np.testing.assert_allclose(uv, ref.img_from_cam(pts), atol=1e-6)
    _, ok = cam.img_from_cam(np.array([[0, 0, -1.0], [0, 0, 0.05]]))
    assert not ok.any()


def test_arrow_lands_on_the_projected_path():
    """A known camera looking along +x at 1.5 m: the path on the floor ahead is drawn exactly
    where COLMAP projects it, including distortion; the part behind the camera is not."""
    cam = Camera("SIMPLE_RADIAL", 800, 600, (600.0, 400.0, 300.0, -0.05))
    pose = look_pose([0.0, 1.5, 0.0], heading=0.0, pitch=-20.0)
    # From 2 m behind the camera to 8 m ahead, then a right turn (+z is right facing +x).
    world = np.array([[-2.0, 0, 0.4], [8.0, 0, 0.4], [8.0, 0, 3.0]])
    runs = project_polyline(cam, pose.R, pose.t, world)
    assert len(runs) == 1
    # Every drawn sample lies on the projection of a world point ahead of the camera.
    cam_pts = world @ pose.R.T + pose.t
    assert cam_pts[0, 2] < 0 < cam_pts[1, 2]
    img = Image.new("RGB", (800, 600), (0, 0, 0))
    drawn = draw_path(img, cam, pose.R, pose.t, world, color=(255, 0, 255))
    assert drawn > 10
    a = np.asarray(img)
    magenta = (a[..., 0] > 200) & (a[..., 1] < 60) & (a[..., 2] > 200)
    import pycolmap

    ref = pycolmap.Camera(model="SIMPLE_RADIAL", width=800, height=600, params=list(cam.params))
    for s in np.linspace(0.3, 0.9, 7):  # points on the first leg, ahead of the camera
        X = world[0] + s * (world[1] - world[0])
        u, v = ref.img_from_cam((pose.R @ X + pose.t)[None])[0]
        if 0 <= u < 800 and 0 <= v < 600:
            i, j = int(v - 0.5), int(u - 0.5)
            assert magenta[max(0, i - 2) : i + 3, max(0, j - 2) : j + 3].any(), (s, u, v)
    # The turn goes right in the image (toward +u), as +z is to the camera's right.
    u_turn = ref.img_from_cam((pose.R @ world[1] + pose.t)[None])[0][0]
    u_end = ref.img_from_cam((pose.R @ world[2] + pose.t)[None])[0][0]
    assert u_end > u_turn
    # Nothing drawn in the top band (above the horizon there is no floor).
    assert not magenta[:150].any()


# --- bundle, service side, CLI ----------------------------------------------------------------


def test_navigation_bundle_routes_images_and_minimap(nav_bundle, nav_truth, tmp_path):
    nav = Navigation.load(nav_bundle, version="0001")
    pois = {p["id"]: p for p in nav.pois()}
    assert {"reading-area", "help-desk", "entrance"} <= set(pois)
    r = nav.route("entrance", "reading-area", heading_deg=0.0)
    ans = nav.route_answer(r)
    assert ans["length_m"] > 1 and ans["path"][0] == pytest.approx(
        pois["entrance"]["position"], abs=1e-3
    )
    assert ans["instructions"][-1]["action"] == "arrive"
    assert json.loads(json.dumps(ans)) == ans  # plain JSON
    photos = photos_from_dir(nav_truth["dir"] / "images")
    for i in range(len(r.instructions)):
        assert nav.has_image(r, i)
        jpeg = nav.instruction_image(r, i, photos)
        im = Image.open(io.BytesIO(jpeg))
        assert im.format == "JPEG" and im.size == (
            nav_truth["camera"].width,
            nav_truth["camera"].height,
        )
    with pytest.raises(IndexError):
        nav.instruction_image(r, len(r.instructions), photos)
    with pytest.raises(KeyError):
        nav.instruction_image(r, 0, lambda name: (_ for _ in ()).throw(KeyError(name)))
    png = nav.minimap(r)
    assert Image.open(io.BytesIO(png)).format == "PNG"
    with pytest.raises(RouteError, match="no POI"):
        nav.route("entrance", "nowhere")
    nav.export("navmesh.obj", tmp_path / "m.obj")
    nav.export("floorplan.geojson", tmp_path / "f.geojson")
    assert (tmp_path / "m.obj").read_text().count("\nf ") == len(nav.router.mesh.triangles)
    assert load_floorplan_geojson(tmp_path / "f.geojson")[2].area > 10


def test_a_one_floor_map_answers_level_0_and_avoids_the_stairs_it_lacks(nav_bundle):
    """docs/navigation.md, "Floors": every instruction and floor-plan feature carries its
    level (0 on a map of one storey), and `avoid: ["stairs"]` gives the same route there,
    since a single floor has no stairs; an unknown kind to avoid is refused."""
    nav = Navigation.load(nav_bundle, version="0001")
    plain = nav.route_answer(nav.route("entrance", "reading-area"))
    avoiding = nav.route_answer(nav.route("entrance", "reading-area", avoid=["stairs"]))
    assert avoiding == plain
    assert plain["instructions"] and all(i["level"] == 0 for i in plain["instructions"])
    assert all(p[1] == 0.0 for p in plain["path"])
    feats = nav.floorplan_geojson()["features"]
    assert {f["properties"]["kind"] for f in feats} >= {"boundary", "obstacle", "walkable"}
    assert all(f["properties"]["level"] == 0 for f in feats)
    with pytest.raises(RouteError, match="avoid: unknown lifts"):
        nav.route("entrance", "reading-area", avoid=["lifts"])


def test_pois_are_checked():
    assert check_poi({"id": "desk", "position": [1, 0, 2]})["name"] == "desk"
    with pytest.raises(PoiError):
        check_poi({"id": "no spaces", "position": [1, 0, 2]})
    with pytest.raises(PoiError):
        check_poi({"id": "x", "position": [1, 0]})


def test_free_space_agrees_with_the_scene_generator(nav_truth):
    """The mesh's free space and shortest_path.free_space describe the same area."""
    boundary, obstacles, walk = nav_truth["floorplan"]
    ours = shapely.from_wkb(build_navmesh(walk).free_wkb)
    theirs = free_space(boundary, [o for o, _ in obstacles], 0.25)
    assert ours.symmetric_difference(theirs).area < 0.002 * theirs.area
