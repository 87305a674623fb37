"""Navigation benchmark: floor plan quality, route optimality and safety, route latency,
build time, instruction-photo rules, and the pictures.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_navigation.py \
        --scene data/scenes/full-1 (--bundle DIR | --model DIR) [--out-dir DIR]
    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_navigation.py --seeds 1-10 --tune 1-2

With `--seeds` (the default without a model): the floor plan over many varied rooms, each
rendered and mapped by the mapping pipeline (bench/navigation_scenes.py, reused), a table
per seed, the worst seed and the split between tuning and report seeds, in
bench/results/navigation_seeds.json, and the worst seeds' plans as pictures
(bench/navigation_seeds.py). Otherwise one scene in depth:

- The cloud: the reconstructed model of the scene (`--bundle`: a map bundle, its model/;
  `--model`: a COLMAP model directory), geo-referenced to the true frame with the GCPs:
  every point seen by 2+ photos with the rays that saw it (the floor plan carves them).
- Floor plan against ground_truth/floorplan.geojson: walkable IoU, obstacle IoU (room minus
  walkable, against the true obstacles) and walkable precision (DESIGN.md).
- Route cases (ground_truth/routes.json): our length (snapping included) / the optimal
  length, and whether the route (snapping segments included) crosses a true obstacle shrunk
  by 0.05 m.
- Latency: Router.route from a loaded mesh on the route cases and random pairs, both
  methods (exact visibility graph, A*+funnel), p50/p99/max; and the funnel's optimality
  against the exact method; Navigation.route (with instructions) too.
- Build time: floor plan and mesh from the reconstructed cloud, and from a 100k-point cloud.
- Instruction photos: the study rule against the coverage rule, scored with the TRUE poses
  and TRUE obstacles (independent of the map): the share of the way to the next turning
  point that the chosen photo shows (in the frame, in front, not hidden).
- Pictures: one route's instruction images and minimap in --out-dir.
Prints tables and writes bench/results/navigation.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.geometry import Pose  # noqa: E402
from pipeline.navigation.build import (  # noqa: E402
    NavigationParams,
    build_navigation,
    observations_from_reconstruction,
)
from pipeline.navigation.floorplan import build_floorplan  # noqa: E402
from pipeline.navigation.instructions import PhotoChooser, _leg_to_next  # noqa: E402
from pipeline.navigation.meshfile import load_floorplan_geojson  # noqa: E402
from pipeline.navigation.navmesh import build_navmesh  # noqa: E402
from pipeline.navigation.pois import scene_pois  # noqa: E402
from pipeline.navigation.projection import Camera  # noqa: E402
from pipeline.navigation.route import Router  # noqa: E402
from pipeline.navigation.service import Navigation, photos_from_dir  # noqa: E402
from pipeline.navigation.synthetic import sample_boxes  # noqa: E402
from pipeline.navigation.views import Views, views_from_reconstruction  # noqa: E402


def rel(p: Path) -> str:
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


def pct(v, q):
    return float(np.percentile(v, q)) if len(v) else None


def rnd(v, nd=4):
    return None if v is None else round(float(v), nd)


def plan_quality(boundary, walk, ours_boundary, ours_walk) -> dict:
    """DESIGN.md's floor-plan figures (navigation_seeds.plan_quality) and both areas."""
    from navigation_seeds import plan_quality as quality

    return {
        **quality(boundary, walk, ours_boundary, ours_walk),
        "walkable_area_m2": ours_walk.area,
        "true_walkable_area_m2": walk.area,
    }


def route_cases(nav: Navigation, cases: list[dict], obstacles) -> list[dict]:
    shrunk = shapely.union_all([o.buffer(-0.05) for o, _ in obstacles])
    out = []
    for c in cases:
        r = nav.router.route(c["from"], c["to"])
        s, g = np.array(c["from"])[[0, 2]], np.array(c["to"])[[0, 2]]
        plan = np.vstack([s, r.plan, g])  # the walk from the true start to the true goal
        length = r.length_m + r.snapped_m["from"] + r.snapped_m["to"]
        out.append(
            {
                "id": c["id"],
                "optimal_m": c["length_m"],
                "length_m": rnd(length),
                "ratio": rnd(length / c["length_m"], 5),
                "crosses_obstacle": bool(shapely.LineString(plan).intersects(shrunk)),
                "partial": r.partial,
                "snapped_m": {k: rnd(v, 3) for k, v in r.snapped_m.items()},
            }
        )
    return out


def latency(router: Router, pairs: np.ndarray, repeat: int = 1) -> dict:
    """Wall time per query, and the query's own CPU time (thread_time): the machine is
    shared, and a query preempted by another process shows in the wall time only."""
    for a, b in pairs[:20]:
        router.route(a, b)  # warm
    ms, cpu = [], []
    for _ in range(repeat):
        for a, b in pairs:
            t, c = time.perf_counter(), time.thread_time()
            router.route(a, b)
            cpu.append((time.thread_time() - c) * 1e3)
            ms.append((time.perf_counter() - t) * 1e3)
    return {"n": len(ms), "p50_ms": rnd(pct(ms, 50)), "p99_ms": rnd(pct(ms, 99)), "max_ms": rnd(max(ms)),
            "cpu_p50_ms": rnd(pct(cpu, 50)), "cpu_p99_ms": rnd(pct(cpu, 99))}  # fmt: skip


def random_pairs(free, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    minx, minz, maxx, maxz = free.bounds
    pts = []
    while len(pts) < 2 * n:
        q = rng.uniform([minx, minz], [maxx, maxz])
        if free.contains(shapely.Point(q)):
            pts.append(q)
    return np.array(pts).reshape(n, 2, 2)


def true_chooser(scene: Path, names: list[str], obstacles) -> tuple[PhotoChooser, dict]:
    """A PhotoChooser over the TRUE poses (for scoring photos independently of the map)."""
    imgs = {i["name"]: i for i in json.loads((scene / "ground_truth/images.json").read_text())}
    cam = json.loads((scene / "ground_truth/scene.json").read_text())["camera"]
    camera = Camera(cam["model"], cam["width"], cam["height"], tuple(cam["params"]))
    poses = [Pose.from_json(imgs[n]["cam_from_world"]) for n in names]
    v = Views(names, np.array([p.R for p in poses]), np.array([p.t for p in poses]),
              np.zeros(len(names), np.int64), [camera], np.zeros((0, 3)),
              np.zeros(1, np.int64), np.zeros(0, np.int64))  # fmt: skip
    return PhotoChooser(v, obstacles), {n: k for k, n in enumerate(names)}


def photo_rules(nav: Navigation, cases: list[dict], scene: Path, true_obstacles) -> dict:
    truth, index = true_chooser(scene, nav.views.names, true_obstacles)
    res: dict = {}
    for rule in ("study", "coverage"):
        shown, times = [], []
        for c in cases:
            nr = nav.route(c["from"], c["to"])
            for ins in nr.instructions:
                t = time.perf_counter()
                v = nav.chooser.choose(nr.plan, ins.vertex, ins.direction_deg, rule)
                times.append((time.perf_counter() - t) * 1e3)
                if v is None:
                    shown.append(0.0)
                    continue
                k = index[nav.views.names[v]]
                world = _leg_to_next(nr.plan, ins.vertex)
                vis = truth.visible_mask(k, world)
                shown.append(float(vis[1:].mean()) if len(vis) > 1 else float(vis[0]))
        res[rule] = {
            "instructions": len(shown),
            "mean_shown": rnd(statistics.fmean(shown)),
            "share_half_shown": rnd(float(np.mean(np.array(shown) >= 0.5))),
            "share_none_shown": rnd(float(np.mean(np.array(shown) == 0))),
            "choose_ms_p50": rnd(pct(times, 50)),
        }
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "data/scenes/full-1"))
    ap.add_argument("--bundle", default=None, help="a map bundle of the scene (uses its model/)")
    ap.add_argument("--model", default=None, help="a COLMAP model of the scene, world frame")
    ap.add_argument("--out-dir", default=str(ROOT / "bench/results/navigation"))
    ap.add_argument("--out", default=str(ROOT / "bench/results/navigation.json"))
    ap.add_argument("--pairs", type=int, default=1000, help="random route pairs for latency")
    ap.add_argument("--seeds", default=None,
                    help="many rooms instead of one scene: varied seeds, e.g. 1-10 (rendered and "
                         "mapped by bench/navigation_scenes.py, reused when present)")  # fmt: skip
    ap.add_argument("--tune", default="1-2", help="with --seeds: the seeds rules were tuned on")
    args = ap.parse_args()
    if args.seeds or not (args.bundle or args.model):
        # Without a model of one scene: the floor plan over many rooms (make bench).
        args.seeds = args.seeds or "1-10"
        return seeds_main(args)
    import pycolmap

    scene = Path(args.scene)
    gt = scene / "ground_truth"
    boundary, true_obstacles, true_walk = load_floorplan_geojson(gt / "floorplan.geojson")
    cases = json.loads((gt / "routes.json").read_text())
    boxes = json.loads((gt / "boxes.json").read_text())
    model = Path(args.bundle) / "model" if args.bundle else Path(args.model) if args.model else None
    if model is None or not model.is_dir():
        ap.error("give --bundle or --model: a reconstructed, geo-referenced model of the scene")
    rec = pycolmap.Reconstruction(str(model))
    params = NavigationParams()
    obs = observations_from_reconstruction(rec)  # what the floor plan is built from
    points, centers = obs.points[params.precise_mask(obs)], obs.cameras  # the precise cloud
    views = views_from_reconstruction(rec)
    print(
        f"model {model}: {len(rec.images)} photos, {len(rec.points3D)} points, {len(points)} used"
    )

    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    bundle = ROOT / "data" / "navbench" / scene.name  # git-ignored: artefacts are MBs
    pois = scene_pois(boxes, true_walk, centers[0, [0, 2]])
    report = build_navigation(bundle, observations=obs, views=views, pois=pois, params=params)
    nav = Navigation.load(bundle)
    q = plan_quality(boundary, true_walk, nav.boundary, nav.walkable)

    # Build time for 100k points: the reconstructed cloud resampled to 100k (with
    # replacement if smaller, plus 1 cm jitter so duplicates are not free), and 100k points
    # sampled from the true geometry; median of 3 runs each.
    rng = np.random.default_rng(0)
    idx = rng.choice(len(points), 100_000, replace=len(points) < 100_000)
    cloud100k = points[idx] + rng.normal(0, 0.01, (100_000, 3))
    room = json.loads((gt / "scene.json").read_text())["room"]
    truth100k = sample_boxes(boxes, 100_000, noise_m=0.015,
                             room=(room["width_m"], room["height_m"], room["depth_m"]))  # fmt: skip
    build = {}
    for name, cloud in (("reconstructed_100k", cloud100k), ("true_geometry_100k", truth100k)):
        fp_t, nm_t = [], []
        for _ in range(3):
            t = time.perf_counter()
            fp = build_floorplan(cloud, centers, params.floorplan)
            fp_t.append(time.perf_counter() - t)
            t = time.perf_counter()
            build_navmesh(fp.walkable, params.navmesh)
            nm_t.append(time.perf_counter() - t)
        build[name] = {"floorplan_s": rnd(statistics.median(fp_t), 3),
                       "navmesh_s": rnd(statistics.median(nm_t), 3)}  # fmt: skip
        if name == "true_geometry_100k":
            build[name]["quality"] = {
                k: rnd(v)
                for k, v in plan_quality(boundary, true_walk, fp.boundary, fp.walkable).items()
            }

    rc = route_cases(nav, cases, true_obstacles)
    ratios = [c["ratio"] for c in rc]
    free = shapely.from_wkb(nav.router.mesh.free_wkb)
    pairs = random_pairs(free, args.pairs)
    case_pairs = np.array([[np.array(c["from"])[[0, 2]], np.array(c["to"])[[0, 2]]] for c in cases])
    lat = {}
    for method in ("visibility", "funnel"):
        router = Router(nav.router.mesh, method)
        lat[method] = {
            "route_cases": latency(router, case_pairs, repeat=20),
            "random_pairs": latency(router, pairs),
        }
    exact, funnel = Router(nav.router.mesh), Router(nav.router.mesh, "funnel")
    fr = np.array(
        [funnel.route(a, b).length_m / max(exact.route(a, b).length_m, 1e-9) for a, b in pairs]
    )
    funnel_opt = {
        "max_ratio": rnd(fr.max(), 5),
        "mean_ratio": rnd(fr.mean(), 5),
        "share_over_1.02": rnd((fr > 1.02).mean()),
    }
    full = []
    for a, b in case_pairs:
        t = time.perf_counter()
        nav.route([a[0], 0, a[1]], [b[0], 0, b[1]], heading_deg=0.0)
        full.append((time.perf_counter() - t) * 1e3)

    rules = photo_rules(nav, cases, scene, true_obstacles)

    # Pictures: the longest route case, from the entrance-like start to its goal.
    case = max(cases, key=lambda c: c["length_m"])
    nr = nav.route(case["from"], case["to"], heading_deg=0.0)
    photos = photos_from_dir(scene / "images")
    written = []
    for i in range(len(nr.instructions)):
        p = out_dir / f"{case['id']}_instruction_{i:02d}.jpg"
        p.write_bytes(nav.instruction_image(nr, i, photos))
        written.append(rel(p))
    (out_dir / f"{case['id']}_minimap.png").write_bytes(nav.minimap(nr))

    result = {
        "scene": rel(scene.resolve()),
        "model": str(model),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "note": "measured with other work running on the same 2 cores",
        },  # fmt: skip
        "cloud": {
            "photos": len(rec.images),
            "points_model": len(rec.points3D),
            "points_used": len(points),
        },
        "floorplan": {k: rnd(v) for k, v in q.items()},
        "build_report": report,
        "build_time": build,
        "route_cases": rc,
        "routes": {
            "n": len(rc),
            "max_ratio": rnd(max(ratios), 5),
            "mean_ratio": rnd(statistics.fmean(ratios), 5),
            "crossing": sum(c["crosses_obstacle"] for c in rc),
            "partial": sum(c["partial"] for c in rc),
        },
        "latency": lat,
        "navigation_route_ms": {"p50": rnd(pct(full, 50)), "p99": rnd(pct(full, 99))},
        "funnel_optimality_random_pairs": funnel_opt,
        "photo_rules": rules,
        "pictures": {
            "route": case["id"],
            "instructions": written,
            "minimap": rel(out_dir / f"{case['id']}_minimap.png"),
        },  # fmt: skip
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))

    f = result["floorplan"]
    print("\nfloor plan (reconstructed cloud)        value    aim")
    print(f"  walkable IoU                          {f['walkable_iou']:.3f}   >= 0.90")
    print(f"  obstacle IoU                          {f['obstacle_iou']:.3f}   >= 0.6")
    print(f"  walkable precision                    {f['walkable_precision']:.3f}   >= 0.97")
    r = result["routes"]
    print(f"\nroute cases ({r['n']})")
    print(f"  max length / optimal                  {r['max_ratio']:.4f}  <= 1.02")
    print(f"  mean length / optimal                 {r['mean_ratio']:.4f}  <= 1.01")
    print(f"  crossing a true obstacle (-0.05 m)    {r['crossing']}       0")
    print(f"  partial                               {r['partial']}")
    print("\nroute query latency (ms)        p50      p99      max   cpu p50  cpu p99")
    for m, d in lat.items():
        for k, v in d.items():
            print(f"  {m:10s} {k:14s} {v['p50_ms']:7.3f}  {v['p99_ms']:7.3f}  {v['max_ms']:7.3f}"
                  f"  {v['cpu_p50_ms']:7.3f}  {v['cpu_p99_ms']:7.3f}")  # fmt: skip
    print(
        f"  Navigation.route (with instructions) p50 {result['navigation_route_ms']['p50']:.3f}  p99 {result['navigation_route_ms']['p99']:.3f}"
    )
    print(
        f"  funnel vs exact on {args.pairs} random pairs: max {funnel_opt['max_ratio']}, mean {funnel_opt['mean_ratio']}, share > 1.02 {funnel_opt['share_over_1.02']}"
    )
    print("\nbuild time (median of 3)       floor plan   mesh")
    for k, v in build.items():
        print(f"  {k:24s} {v['floorplan_s']:8.3f} s  {v['navmesh_s']:6.3f} s")
    print("\ninstruction photo rule   mean shown   >= half shown   none shown   choose p50 ms")
    for k, v in rules.items():
        print(
            f"  {k:10s}             {v['mean_shown']:.3f}        {v['share_half_shown']:.3f}          {v['share_none_shown']:.3f}        {v['choose_ms_p50']:.2f}"
        )
    print(f"\npictures in {out_dir}; results in {args.out}")
    return 0


def seeds_main(args) -> int:
    """`--seeds`: the floor plan over many varied rooms (bench/navigation_seeds.py)."""
    import navigation_scenes as scenes
    import navigation_seeds as ns

    seeds = scenes.parse_seeds(args.seeds)
    tune = set(scenes.parse_seeds(args.tune)) if args.tune else set()
    load = os.getloadavg()
    rows = []
    for seed in seeds:
        scenes.ensure(seed)
        row = ns.evaluate(scenes.scene_dir(seed), scenes.map_dir(seed))
        # Side by side: the same map's plan from the precise points alone, without the
        # rays (the method before free-space carving).
        before = ns.evaluate(scenes.scene_dir(seed), scenes.map_dir(seed), rays=False)
        row["without_rays"] = {k: before[k] for k in ns.BEFORE_KEYS}
        row["seed"] = seed
        row["split"] = "tune" if seed in tune else "report"
        rows.append(row)
        print(ns.table([row]).splitlines()[-1], flush=True)
    report = [r for r in rows if r["split"] == "report"]
    tuned = [r for r in rows if r["split"] == "tune"]
    out_dir = Path(args.out_dir)
    pictures = {}
    for group, rs in (("report", report), ("tune", tuned)):
        if rs:
            w = ns.worst(rs)
            pictures[group] = rel(ns.plan_picture(w, scenes.scene_dir(w["seed"]),
                                                  out_dir / f"worst_{group}_{w['scene']}.png"))  # fmt: skip
    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "load_average_start": [round(v, 2) for v in load],
                    "load_average_end": [round(v, 2) for v in os.getloadavg()]},
        "tuning_seeds": sorted(tune & set(seeds)),
        "report_seeds": [r["seed"] for r in report],
        "summary_report": ns.summary(report) if report else None,
        "summary_tune": ns.summary(tuned) if tuned else None,
        "summary_report_without_rays": ns.summary([r["without_rays"] | {"scene": r["scene"]}
                                                   for r in report]) if report else None,
        "pictures_worst": pictures,
        "seeds": [{k: v for k, v in r.items() if not k.startswith("_")} for r in rows],
    }  # fmt: skip
    out = Path(args.out) if args.out != str(ROOT / "bench/results/navigation.json") else (
        ROOT / "bench/results/navigation_seeds.json")  # fmt: skip
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print("\nper seed")
    print(ns.table(rows))
    print("\nthe same maps without the rays (precise points only, the previous method)")
    print(ns.table([{**r["without_rays"], "scene": r["scene"], "split": r["split"]} for r in rows]))
    for name, summ in (("report seeds (never looked at while tuning)", result["summary_report"]),
                       ("tuning seeds", result["summary_tune"])):  # fmt: skip
        if summ:
            print(f"\n{name}: worst seed {summ['worst_seed']}")
            print(
                f"  walkable IoU mean {summ['walkable_iou']['mean']} min {summ['walkable_iou']['min']};"
                f" precision min {summ['walkable_precision']['min']}; obstacle IoU mean"
                f" {summ['obstacle_iou']['mean']} min {summ['obstacle_iou']['min']}"
            )
            print(f"  coverage min {summ['coverage_min']}; crossing {summ['crossing']}; worst route"
                  f" {summ['max_ratio']}; mean route (worst seed) {summ['mean_ratio']['max']};"
                  f" route p99 {summ['route_p99_ms']} ms")  # fmt: skip
    print(f"\nload average {load[0]:.2f} at the start; pictures {pictures}; results in {rel(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
