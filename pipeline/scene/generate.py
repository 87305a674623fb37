"""`indoornav scene generate`: render a scene and write its ground truth (docs/scene.md)."""

from __future__ import annotations

import csv
import io
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely
from PIL import Image, TiffImagePlugin
from shapely.geometry import box as rect

from pipeline import exif as pipeline_exif
from pipeline.geometry import Pose, look_pose
from pipeline.scene import layout as lay
from pipeline.scene.render import Camera, Lighting, Renderer
from pipeline.scene.trajectory import CLEARANCE, building_walk, mapping_walk, perturbed
from pipeline.shortest_path import VisibilityGraph, free_space

SCHEMA = "indoornav-scene/1"
# Bumped when the same seed renders other photos (2: turns while walking on; 3: notices
# between the posters on the walls; 4: the EXIF 35 mm focal tag by the CIPA reading, 27
# instead of 28 mm, same pixels), so that an older render is not reused.
GENERATOR = 4
AGENT_RADIUS = 0.25
MAKE, MODEL = "IndoorNav", "RenderCam 4:3"
SENSOR_WIDTH_MM = 6.4  # a typical phone main sensor
# 800x600, about 65 degrees across: a phone's main camera at a modest resolution.
CAMERA = Camera(width=800, height=600, f=628.0, k=-0.03)

QUERY_COUNTS = {
    "small": {
        "mapping": 3,
        "novel": 3,
        "lighting": 3,
        "blur": 3,
        "moved": 3,
        "outside": 2,
        "blank": 2,
    },
    "full": {
        "mapping": 10,
        "novel": 10,
        "lighting": 10,
        "blur": 10,
        "moved": 6,
        "outside": 6,
        "blank": 4,
    },
}
QUERY_COUNTS["varied"] = QUERY_COUNTS["full"]
QUERY_COUNTS["tworooms"] = QUERY_COUNTS["small"]
QUERY_COUNTS["large"] = QUERY_COUNTS["full"]
ROUTE_COUNTS = {"small": 6, "full": 24, "varied": 30, "tworooms": 12, "large": 24}
SIZES = tuple(QUERY_COUNTS)
GCP_COUNT = 6  # at least; one every GCP_EVERY photos in a longer walk
GCP_EVERY = 50


def gcp_count(n_photos: int) -> int:
    return max(GCP_COUNT, round(n_photos / GCP_EVERY))


@dataclass
class Query:
    name: str
    variant: str
    positive: bool
    pose: Pose
    room: str
    level: int | None = None  # a building's storey (None: not in the building)


def exif_bytes(cam: Camera) -> bytes:
    exif = Image.Exif()
    exif[0x010F] = MAKE
    exif[0x0110] = MODEL
    sub = exif.get_ifd(0x8769)
    f_mm = cam.f * SENSOR_WIDTH_MM / cam.width
    sub[0x920A] = TiffImagePlugin.IFDRational(round(f_mm * 1000), 1000)  # FocalLength
    sub[0xA405] = focal_35mm(cam)
    return exif.tobytes()


def focal_35mm(cam: Camera) -> int:
    """The FocalLengthIn35mmFilm tag of the camera (whole mm): its focal length over the
    diagonal, as EXIF defines it and pipeline.exif (and COLMAP) read it back. 628 px on
    800x600 writes 27 mm, read back as 624 px. Renders before this rule wrote 28 mm
    (36 mm across the long side), read as 647 px: the same pixels, and mapping refines the
    focal length either way."""
    return round(pipeline_exif.focal_35mm_from_px(cam.f, cam.width, cam.height))


def save_jpeg(path: Path, rgb: np.ndarray, cam: Camera, quality: int = 92) -> None:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "JPEG", quality=quality, exif=exif_bytes(cam))
    tmp = path.with_suffix(".part")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)


def _sensor_noise(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    noisy = rgb.astype(np.float32) + rng.normal(0, 1.5, rgb.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


def motion_blur(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(9, 16))
    k = np.zeros((n, n), np.float32)
    k[n // 2] = 1.0
    rot = cv2.getRotationMatrix2D((n / 2 - 0.5, n / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
    k = cv2.warpAffine(k, rot, (n, n))
    return cv2.filter2D(rgb, -1, k / k.sum())


# Rendering runs in worker processes that inherit the renderers (fork), so each texture set
# is built once per scene variant, not per photo.
_RENDERERS: dict[str, Renderer] = {}


def _render_job(job: tuple) -> np.ndarray:
    key, pose_R, pose_t, light, seed, post = job
    rgb = _RENDERERS[key].render(CAMERA, Pose(pose_R, pose_t), light)
    rng = np.random.default_rng(seed)
    if post == "blur":
        rgb = motion_blur(rgb, rng)
    return _sensor_noise(rgb, rng)


def _render_all(
    jobs: list[tuple], paths: list[Path], workers: int, progress: Callable[[int, int], None]
) -> None:
    ctx = mp.get_context("fork")
    done = 0
    if workers <= 1:
        it = map(_render_job, jobs)
        pool = None
    else:
        pool = ctx.Pool(workers)
        it = pool.imap(_render_job, jobs, chunksize=2)
    try:
        for rgb, path in zip(it, paths, strict=True):
            save_jpeg(path, rgb, CAMERA)
            done += 1
            progress(done, len(jobs))
    finally:
        if pool is not None:
            pool.close()
            pool.join()


def _pose_json(pose: Pose) -> dict:
    return {
        "cam_from_world": pose.to_json(),
        "position": [round(float(v), 6) for v in pose.center],
        "heading_deg": round(pose.heading_deg, 4),
    }


def _sees(pose: Pose, point: np.ndarray, max_dist: float = 6.0) -> bool:
    p = pose.R @ point + pose.t
    if p[2] <= 0.5 or p[2] > max_dist:
        return False
    uv = CAMERA.project(p[None])[0]
    return (
        0.2 * CAMERA.width < uv[0] < 0.8 * CAMERA.width
        and 0.2 * CAMERA.height < uv[1] < 0.85 * CAMERA.height
    )


def make_queries(scene: lay.Scene, shots, size: str, rng) -> list[Query]:
    counts = QUERY_COUNTS[size]
    out: list[Query] = []
    bases = [s.pose for s in shots]

    def pick(pred=lambda p: True) -> Pose:
        cands = [p for p in bases if pred(p)]
        return cands[int(rng.integers(len(cands)))]

    def add(variant: str, positive: bool, pose: Pose, room: str = scene.name) -> None:
        out.append(Query(f"q{len(out):03d}_{variant}.jpg", variant, positive, pose, room))

    for variant in ("mapping", "lighting", "blur"):
        for _ in range(counts[variant]):
            pose = None
            while pose is None:
                pose = perturbed(scene, pick(), rng, 0.18, (1.0, 5.0))
            add(variant, True, pose)
    for _ in range(counts["novel"]):
        pose = None
        while pose is None:
            pose = perturbed(scene, pick(), rng, 1.0, (20.0, 35.0), pitch=(-12.0, 8.0))
            if (
                pose is not None
                and min(np.linalg.norm(pose.center - b.center) for b in bases) < 0.4
            ):
                pose = None
        add("novel", True, pose)
    target = _movable_centre(scene)
    for _ in range(counts["moved"]):
        pose = None
        while pose is None:
            pose = perturbed(scene, pick(lambda p: _sees(p, target)), rng, 0.18, (1.0, 5.0))
        add("moved", True, pose)
    # Negatives: an unmapped room, and close-ups of bare wall.
    ann = lay.annex()
    while sum(q.variant == "outside" for q in out) < counts["outside"]:
        c = (rng.uniform(1.0, ann.width - 1.0), 1.55, rng.uniform(1.0, ann.depth - 1.0))
        if lay.free_of_obstacles(ann, c[0], c[2], CLEARANCE):
            add(
                "outside", False, look_pose(c, rng.uniform(-180, 180), rng.uniform(-5, 2)), ann.name
            )
    spans = list(scene.blank_spans)
    for k in range(counts["blank"]):
        wall, a, b = spans[k % len(spans)]
        s = rng.uniform(a + 0.5, b - 0.5)
        # Spans are along the face's texture columns (layout.face_frame): +z from z = 0 on
        # the east wall, +x from x = -0.2 (the wall box's corner) on the south wall.
        if wall == "wall_east":
            c, heading = (scene.width - 0.6, 1.45, s), 0.0
        else:
            c, heading = (s - 0.2, 1.45, 0.6), -90.0
        add("blank", False, look_pose(c, heading + rng.uniform(-6, 6), rng.uniform(-4, 4)))
    return out


def route_cases(scene: lay.Scene, n: int, rng) -> list[dict]:
    free = free_space(scene.room, [b.footprint for b in scene.obstacles], AGENT_RADIUS)
    graph = VisibilityGraph.build(free)
    cases: list[dict] = []
    minx, minz, maxx, maxz = free.bounds
    while len(cases) < n:
        a = np.array([rng.uniform(minx, maxx), rng.uniform(minz, maxz)])
        b = np.array([rng.uniform(minx, maxx), rng.uniform(minz, maxz)])
        if np.linalg.norm(a - b) < 3.0:
            continue
        if not all(lay.free_of_obstacles(scene, *p, AGENT_RADIUS + 0.05) for p in (a, b)):
            continue
        length, path = graph.shortest(a, b)
        if not math.isfinite(length):
            continue
        cases.append(
            {
                "id": f"r{len(cases):02d}",
                "from": [round(a[0], 5), 0.0, round(a[1], 5)],
                "to": [round(b[0], 5), 0.0, round(b[1], 5)],
                "agent_radius_m": AGENT_RADIUS,
                "length_m": round(length, 5),
                "path": [[round(x, 5), 0.0, round(z, 5)] for x, z in path],
            }
        )
    return cases


def building_queries(scene: lay.Scene, shots, size: str, rng) -> list[Query]:
    """make_queries for a building (layout.building): the positive variants drawn from
    the photos of each floor's loop in turn (floor 0, 1, ...), each query on its base
    photo's floor and kept clear of that floor's obstacles; `moved` and `blank` on floor 0
    (its chair moves, its walls have the blank stretches); `outside` in the annex."""
    counts = QUERY_COUNTS[size]
    out: list[Query] = []
    loops = {
        k: [s.pose for s in shots if s.segment == f"floor{k}_loop"] for k in range(scene.floors)
    }

    def add(variant, positive, pose, level, room=scene.name) -> None:
        out.append(Query(f"q{len(out):03d}_{variant}.jpg", variant, positive, pose, room, level))

    def near(level, shift, yaw, pitch=(-6.0, 3.0), pred=lambda p: True) -> Pose:
        bases = [p for p in loops[level] if pred(p)]
        while True:
            base = bases[int(rng.integers(len(bases)))]
            pose = perturbed(scene, base, rng, shift, yaw, pitch, level=level)
            if pose is not None:
                return pose

    for variant in ("mapping", "lighting", "blur"):
        for i in range(counts[variant]):
            level = i % scene.floors
            add(variant, True, near(level, 0.18, (1.0, 5.0)), level)
    for i in range(counts["novel"]):
        level = i % scene.floors
        while True:
            pose = near(level, 1.0, (20.0, 35.0), (-12.0, 8.0))
            if min(np.linalg.norm(pose.center - b.center) for b in loops[level]) >= 0.4:
                break
        add("novel", True, pose, level)
    target = _movable_centre(scene)
    for _ in range(counts["moved"]):
        add("moved", True, near(0, 0.18, (1.0, 5.0), pred=lambda p: _sees(p, target)), 0)
    ann = lay.annex()
    while sum(q.variant == "outside" for q in out) < counts["outside"]:
        c = (rng.uniform(1.0, ann.width - 1.0), 1.55, rng.uniform(1.0, ann.depth - 1.0))
        if lay.free_of_obstacles(ann, c[0], c[2], CLEARANCE):
            pose = look_pose(c, rng.uniform(-180, 180), rng.uniform(-5, 2))
            add("outside", False, pose, None, ann.name)
    spans = list(scene.blank_spans)
    for k in range(counts["blank"]):
        wall, a, b = spans[k % len(spans)]
        s = rng.uniform(a + 0.5, b - 0.5)
        if wall == "wall_east":
            c, heading = (scene.width - 0.6, 1.45, s), 0.0
        else:
            c, heading = (s - 0.2, 1.45, 0.6), -90.0
        pose = look_pose(c, heading + rng.uniform(-6, 6), rng.uniform(-4, 4))
        add("blank", False, pose, 0)
    return out


def _p3(x: float, y: float, z: float) -> list[float]:
    return [round(float(x), 5), round(float(y), 5), round(float(z), 5)]


def building_route_cases(scene: lay.Scene, n: int, rng) -> list[dict]:
    """Route cases of a building: half on one floor (as route_cases, floors in turn),
    half between floors. A case between floors climbs the stairs: its length is the
    shortest path on the start floor's true plan to the stair's foot, plus the stair
    (connector length_m: the approach, the pitch line, the approach at the top), plus the
    shortest path on the goal floor from the stair's top foot (through the floors
    between, stair to stair); `path` is that route in 3-D ([x, y, z], y the height of
    the floor or the stair's pitch line). `avoid_stairs` gives the same case by the lift
    (its length_m: the vertical ride). Points are [x, y, z] with y the floor's height;
    `levels` [from, to]."""
    graphs = {}
    for k in range(scene.floors):
        free = free_space(scene.room, scene.blocked_on(k), AGENT_RADIUS)
        graphs[k] = VisibilityGraph.build(free)
    stairs = {c["level_a"]: c for c in scene.connectors if c["kind"] == "stairs"}
    lifts = {c["level_a"]: c for c in scene.connectors if c["kind"] == "lift"}
    ys = scene.levels

    def leg(level, a, b) -> tuple[float, list]:
        length, path = graphs[level].shortest(np.asarray(a, float), np.asarray(b, float))
        return length, [_p3(x, ys[level], z) for x, z in path]

    def across(la, lb, a, b, conns) -> tuple[float, list]:
        """From a (floor la) to b (floor lb > la) by connectors conns[la], conns[la+1]..."""
        total, path, here = 0.0, [], a
        for k in range(la, lb):
            c = conns[k]
            d, p = leg(k, here, c["foot_a"])
            total += d + c["length_m"]
            path += p
            if c["kind"] == "stairs":
                path += [_p3(*c["bottom"]), _p3(*c["top"])]
            here = c["foot_b"]
        d, p = leg(lb, here, b)
        return total + d, path + p

    cases: list[dict] = []
    minx, minz, maxx, maxz = scene.room.bounds
    while len(cases) < n:
        cross = len(cases) % 2 == 1
        la = int(rng.integers(scene.floors))
        lb = int(rng.integers(scene.floors - 1)) if cross else la
        if cross and lb >= la:
            lb += 1
        a = np.array([rng.uniform(minx, maxx), rng.uniform(minz, maxz)])
        b = np.array([rng.uniform(minx, maxx), rng.uniform(minz, maxz)])
        if np.linalg.norm(a - b) < 3.0 and not cross:
            continue
        ok = lay.free_of_obstacles(scene, *a, AGENT_RADIUS + 0.05, la)
        if not (ok and lay.free_of_obstacles(scene, *b, AGENT_RADIUS + 0.05, lb)):
            continue
        lo, hi, p, q = (la, lb, a, b) if la <= lb else (lb, la, b, a)
        if lo == hi:
            length, path = leg(lo, p, q)
            alt = None
        else:
            length, path = across(lo, hi, p, q, stairs)
            alt = across(lo, hi, p, q, lifts)
        if not math.isfinite(length):
            continue
        if la > lb:  # walked down: the same route the other way
            path = path[::-1]
        case = {
            "id": f"r{len(cases):02d}",
            "from": _p3(a[0], ys[la], a[1]),
            "to": _p3(b[0], ys[lb], b[1]),
            "levels": [la, lb],
            "agent_radius_m": AGENT_RADIUS,
            "length_m": round(length, 5),
            "path": path,
        }
        if alt is not None:
            case["via"] = "stairs"
            alt_len, alt_path = alt
            case["avoid_stairs"] = {
                "via": "lift",
                "length_m": round(alt_len, 5),
                "path": alt_path if la < lb else alt_path[::-1],
            }
        cases.append(case)
    return cases


def building_floorplan(scene: lay.Scene) -> dict:
    """floorplan_geojson of a building: a boundary, the obstacles (a flight of stairs as
    one, object "stairs"; the stairwell openings, object "opening", as tall as their
    railing) and the walkable floor of each level, every feature with
    properties.level; then each connector (kind "stairs" or "lift", its footprint, with
    level_a/level_b, foot_a/foot_b and length_m; properties.level is level_a)."""

    def feat(geom, props):
        return {"type": "Feature", "geometry": geom.__geo_interface__, "properties": props}

    feats = []
    for k in range(scene.floors):
        feats.append(feat(scene.room, {"kind": "boundary", "level": k}))
        flights: dict[str, list[lay.Box]] = {}
        for b in scene.obstacles_on(k):
            if b.kind == "stairs":  # a flight's steps: one obstacle, as tall as its top
                flights.setdefault(b.label.split("_step_")[0], []).append(b)
                continue
            props = {"kind": "obstacle", "label": b.label, "object": b.kind,
                     "height_m": round(b.max[1] - scene.levels[k], 3), "level": k}  # fmt: skip
            feats.append(feat(b.footprint, props))
        for label, steps in flights.items():
            top = max(b.max[1] for b in steps) - scene.levels[k]
            props = {"kind": "obstacle", "label": label, "object": "stairs",
                     "height_m": round(top, 3), "level": k}  # fmt: skip
            feats.append(feat(shapely.union_all([b.footprint for b in steps]), props))
        for i, (lv, r) in enumerate(scene.openings):
            if lv == k:
                rail = max(b.max[1] for b in scene.obstacles_on(k) if b.kind == "railing")
                props = {"kind": "obstacle", "label": f"opening_{i}", "object": "opening",
                         "height_m": round(rail - scene.levels[k], 3), "level": k}  # fmt: skip
                feats.append(feat(rect(*r), props))
        feats.append(feat(scene.walkable(k), {"kind": "walkable", "level": k}))
    for c in scene.connectors:
        props = {k: v for k, v in c.items() if k != "footprint"}
        feats.append(feat(rect(*c["footprint"]), {**props, "level": c["level_a"]}))
    return {"type": "FeatureCollection", "features": feats}


def floorplan_geojson(scene: lay.Scene) -> dict:
    if scene.floors > 1:
        return building_floorplan(scene)

    def feat(geom, props):
        return {"type": "Feature", "geometry": geom.__geo_interface__, "properties": props}

    feats = [feat(scene.room, {"kind": "boundary"})]
    for b in scene.obstacles:
        feats.append(
            feat(
                b.footprint,
                {
                    "kind": "obstacle",
                    "label": b.label,
                    "object": b.kind,
                    "height_m": round(b.max[1], 3),
                },
            )
        )
    feats.append(feat(scene.walkable(), {"kind": "walkable"}))
    return {"type": "FeatureCollection", "features": feats}


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".part")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _bar(label: str):
    def progress(i: int, n: int) -> None:
        if i == n or i % max(1, n // 5) == 0:
            _log(f"  {label}: {i}/{n}")

    return progress


def scene_and_walk(
    seed: int, size: str, floors: int = 1
) -> tuple[lay.Scene, list, np.random.Generator]:
    """The scene, the photographer's walk and the generator that drew it (queries and
    route cases go on drawing from it). A `varied` layout is drawn again (the next
    attempt of the same seed) until the walk fits it. floors >= 2: a building of `small`
    floors (layout.building, trajectory.building_walk)."""
    if floors > 1:
        scene = lay.building(floors, size)
        rng = np.random.default_rng([seed, 7, 19, floors])
        return scene, building_walk(scene, rng), rng
    if size != "varied":
        scene = lay.tworooms() if size == "tworooms" else lay.library(size)
        rng = np.random.default_rng([seed, 7])
        return scene, mapping_walk(scene, size, rng), rng
    for attempt in range(100):
        scene = lay.varied(seed, attempt)
        rng = np.random.default_rng([seed, 7, attempt])
        try:
            shots = mapping_walk(scene, size, rng)
        except ValueError:
            continue
        if scene.movable and any(_sees(s.pose, _movable_centre(scene)) for s in shots):
            return scene, shots, rng
    raise RuntimeError(f"no varied layout of seed {seed} fits the photographer's walk")


def _movable_centre(scene: lay.Scene) -> np.ndarray:
    label = scene.movable[0]
    moved = next(b for b in scene.with_moved_object().boxes if b.label == label)
    return (np.array(moved.min) + np.array(moved.max)) / 2


def generate(
    out: str | os.PathLike,
    seed: int = 1,
    size: str = "small",
    workers: int | None = None,
    contact_sheet: bool = True,
    floors: int = 1,
    render: bool = True,
) -> dict:
    """Render the scene into `out`; returns the contents of ground_truth/scene.json.
    An existing complete render for the same seed and size is reused. floors >= 2: a
    building of that many `small` storeys joined by stairs and a lift (layout.building);
    its ground truth gains levels (docs/scene.md). render=False: the ground truth only,
    no photos (scene.json says "rendered": false and is never reused as a render)."""
    out = Path(out)
    meta_path = out / "ground_truth" / "scene.json"
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if (meta.get("schema"), meta.get("generator"), meta.get("seed"), meta.get("size")) == (
            SCHEMA,
            GENERATOR,
            seed,
            size,
        ) and (meta.get("floors", 1), meta.get("rendered", True)) == (floors, True):
            _log(f"scene: reusing the render in {out}")
            return meta
    if size not in QUERY_COUNTS:
        raise ValueError(f"unknown scene size {size!r}: {', '.join(SIZES)}")
    if floors < 1 or (floors > 1 and size != "small"):
        raise ValueError(f"a building of {floors} floors is made of small floors only")
    workers = workers or min(2, os.cpu_count() or 1)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    for d in ("images", "queries", "ground_truth"):
        (out / d).mkdir(parents=True, exist_ok=True)
    scene, shots, rng = scene_and_walk(seed, size, floors)
    if floors > 1:
        queries = building_queries(scene, shots, size, rng)
    else:
        queries = make_queries(scene, shots, size, rng)
    if render:
        _RENDERERS["main"] = Renderer(scene, seed)
        _RENDERERS["moved"] = Renderer(scene.with_moved_object(), seed)
        _RENDERERS["annex"] = Renderer(lay.annex(), seed + 1000)
    timings["textures"] = time.perf_counter() - t0

    if render:
        _log(f"scene: rendering {len(shots)} mapping photos of {scene.name} into {out}")
    t1 = time.perf_counter()
    names = [f"{i:04d}.jpg" for i in range(len(shots))]
    jobs = [
        ("main", s.pose.R, s.pose.t, Lighting(), [seed, 1, i], None) for i, s in enumerate(shots)
    ]
    if render:
        _render_all(jobs, [out / "images" / n for n in names], workers, _bar("mapping photos"))
    timings["mapping_photos"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    dim = Lighting(gain=0.7, ambient=0.55, lamp=0.45, tint=(1.0, 0.86, 0.68), lamps_off=(0, 2, 5))
    qjobs = []
    for i, q in enumerate(queries):
        key = {"moved": "moved", "outside": "annex"}.get(q.variant, "main")
        light = dim if q.variant == "lighting" else Lighting()
        qjobs.append(
            (key, q.pose.R, q.pose.t, light, [seed, 2, i], "blur" if q.variant == "blur" else None)
        )
    if render:
        qpaths = [out / "queries" / q.name for q in queries]
        _render_all(qjobs, qpaths, workers, _bar("query photos"))
    timings["query_photos"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    gt = out / "ground_truth"
    # A building's entries say their storey ("level") and what the photographer stood
    # on ("ground_y": the floor's or the stair tread's height); a one-floor scene's
    # entries are as before (level 0).
    many = floors > 1
    _write_json(
        gt / "images.json",
        [
            {"name": n, **_pose_json(s.pose), "segment": s.segment}
            | ({"level": s.level, "ground_y": s.ground} if many else {})
            for n, s in zip(names, shots, strict=True)
        ],
    )
    _write_json(
        gt / "queries.json",
        [
            {
                "name": q.name,
                "variant": q.variant,
                "positive": q.positive,
                "room": q.room,
                **_pose_json(q.pose),
            }
            | ({"level": q.level} if many else {})
            for q in queries
        ],
    )
    _write_json(gt / "floorplan.geojson", floorplan_geojson(scene))
    _write_json(
        gt / "boxes.json",
        [b.to_json() | ({"level": b.level} if many else {}) for b in scene.boxes],
    )
    n_gcp = gcp_count(len(shots))
    gcp_idx = np.linspace(0, len(shots) - 1, n_gcp + 2)[1:-1].round().astype(int)
    with open(gt / "gcp.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "x", "y", "z"])
        for i in gcp_idx:
            w.writerow([names[i], *(f"{v:.4f}" for v in shots[i].pose.center)])
    if many:
        routes = building_route_cases(scene, 2 * ROUTE_COUNTS[size], rng)
    else:
        routes = route_cases(scene, ROUTE_COUNTS[size], rng)
    _write_json(gt / "routes.json", routes)
    timings["ground_truth"] = time.perf_counter() - t3
    timings["total"] = time.perf_counter() - t0
    meta = {
        "schema": SCHEMA,
        "generator": GENERATOR,
        "seed": seed,
        "size": size,
        "scene": scene.name,
        "room": {"width_m": scene.width, "depth_m": scene.depth, "height_m": scene.height},
        "camera": {
            "model": "SIMPLE_RADIAL",
            "width": CAMERA.width,
            "height": CAMERA.height,
            "params": CAMERA.params,
            "focal_length_mm": round(CAMERA.f * SENSOR_WIDTH_MM / CAMERA.width, 3),
            "focal_length_35mm": focal_35mm(CAMERA),
            "make": MAKE,
            "model_name": MODEL,
        },
        "agent_radius_m": AGENT_RADIUS,
        "camera_clearance_m": CLEARANCE,
        "counts": {"images": len(shots), "queries": len(queries), "gcps": n_gcp},
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
    }
    if many:
        meta |= {
            "floors": floors,
            "levels": list(scene.levels),
            "storey_height_m": scene.storey_height,
            "connectors": list(scene.connectors),
            "openings": [{"level": lv, "rect": list(r)} for lv, r in scene.openings],
        }
    if not render:
        meta["rendered"] = False
        contact_sheet = False
    if contact_sheet:
        from pipeline.scene.contact_sheet import write_contact_sheet

        write_contact_sheet(out, out / "contact_sheet.png")
    _RENDERERS.clear()
    _write_json(meta_path, meta)  # last: its presence marks a complete render
    if render:
        _log(f"scene: {len(shots)} photos and {len(queries)} queries in {timings['total']:.1f} s")
    return meta


CHANGED_QUERIES = {"changed_area": 12, "elsewhere": 12}


def generate_changed(
    out: str | os.PathLike,
    seed: int = 1,
    size: str = "small",
    changed: int = 2,
    workers: int | None = None,
    visit: int = 0,
) -> dict:
    """The scene of `seed`/`size` after `changed` changes (pipeline/scene/change.py),
    rendered into `out` (the changed state's directory, beside the scene's own): images/
    (the contributor's photos of the changed area, in the new state), queries/ (positive
    photos of the new state: near the change and elsewhere) and ground_truth/ (the new
    state's floor plan, boxes and route cases, changes.json, images.json, queries.json,
    scene.json last). An existing complete render is reused. `visit` > 0: another visit
    to the same changed state, the contributor's photos taken from other places (named
    v<visit>-r000.jpg, ...), for refreshing the same area again."""
    from pipeline.scene.change import changed_scene, refresh_walk

    out = Path(out)
    meta_path = out / "ground_truth" / "scene.json"
    key = (SCHEMA, GENERATOR, seed, size, changed, visit)
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        fields = ("schema", "generator", "seed", "size", "changed")
        if (*(meta.get(k) for k in fields), meta.get("visit", 0)) == key:
            _log(f"scene: reusing the changed render in {out}")
            return meta
    workers = workers or min(2, os.cpu_count() or 1)
    t0 = time.perf_counter()
    base, base_shots, _ = scene_and_walk(seed, size)
    scene, changes = changed_scene(base, changed, seed)
    again = [visit] if visit else []  # the first visit draws as before
    rng = np.random.default_rng([seed, 18, changed, 1, *again])
    shots = refresh_walk(scene, changes, rng)
    if not shots:
        raise RuntimeError("no refresh photo could be placed around the changes")
    queries: list[Query] = []
    for variant, n in CHANGED_QUERIES.items():
        bases = [s.pose for s in shots] if variant == "changed_area" else [
            s.pose for s in base_shots
        ]  # fmt: skip
        while sum(q.variant == variant for q in queries) < n:
            b = bases[int(rng.integers(len(bases)))]
            pose = perturbed(scene, b, rng, 0.4, (3.0, 15.0))
            if pose is not None:
                name = f"q{len(queries):03d}_{variant}.jpg"
                queries.append(Query(name, variant, True, pose, scene.name))
    for d in ("images", "queries", "ground_truth"):
        (out / d).mkdir(parents=True, exist_ok=True)
    _RENDERERS["changed"] = Renderer(scene, seed)
    _log(f"scene: rendering {len(shots)} photos of the changed area of {base.name} into {out}")
    names = [f"{f'v{visit}-' if visit else ''}r{i:03d}.jpg" for i in range(len(shots))]
    jobs = [
        ("changed", s.pose.R, s.pose.t, Lighting(), [seed, 18, 1, i, *again], None)
        for i, s in enumerate(shots)
    ]
    _render_all(jobs, [out / "images" / n for n in names], workers, _bar("refresh photos"))
    qjobs = [
        ("changed", q.pose.R, q.pose.t, Lighting(), [seed, 18, 2, i], None)
        for i, q in enumerate(queries)
    ]
    _render_all(qjobs, [out / "queries" / q.name for q in queries], workers, _bar("query photos"))
    _RENDERERS.clear()
    gt = out / "ground_truth"
    _write_json(gt / "images.json", [
        {"name": n, **_pose_json(s.pose), "segment": s.segment}
        for n, s in zip(names, shots, strict=True)
    ])  # fmt: skip
    _write_json(gt / "queries.json", [
        {"name": q.name, "variant": q.variant, "positive": q.positive, "room": q.room,
         **_pose_json(q.pose)} for q in queries
    ])  # fmt: skip
    _write_json(gt / "changes.json", changes)
    _write_json(gt / "floorplan.geojson", floorplan_geojson(scene))
    _write_json(gt / "boxes.json", [b.to_json() for b in scene.boxes])
    _write_json(gt / "routes.json", route_cases(scene, ROUTE_COUNTS[size], rng))
    from pipeline.scene.contact_sheet import write_contact_sheet

    write_contact_sheet(out, out / "contact_sheet.png")
    meta = {
        "schema": SCHEMA,
        "generator": GENERATOR,
        "seed": seed,
        "size": size,
        "changed": changed,
        **({"visit": visit} if visit else {}),
        "scene": scene.name,
        "base_scene": base.name,
        "changes": changes,
        "counts": {"images": len(shots), "queries": len(queries)},
        "timings_s": {"total": round(time.perf_counter() - t0, 2)},
    }
    _write_json(meta_path, meta)  # last: its presence marks a complete render
    _log(f"scene: {len(shots)} refresh photos and {len(queries)} queries of {scene.name}")
    return meta
