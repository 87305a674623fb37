"""Floor plans over many rendered rooms: per-seed quality from the project's own
reconstruction, the worst seed, and the split between tuning and report seeds.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_navigation.py --seeds 1-10 --tune 1-3

Each seed is a `varied` scene (`indoornav scene generate --size varied`), rendered and
mapped by bench/navigation_scenes.py (reused when present). Per seed: walkable IoU and
precision, obstacle IoU (room minus walkable, against the true obstacles), the share of
each true obstacle of 0.15 m^2 or more that is not walkable (its minimum), the unknown
area, route cases crossing a true obstacle shrunk by 0.05 m, worst and mean route length
over the optimum, route latency. Tuning seeds are the ones rules were chosen on; report
seeds were never looked at while tuning.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.navigation.build import (  # noqa: E402
    NavigationParams,
    Observations,
    observations_from_reconstruction,
)
from pipeline.navigation.floorplan import Rays, build_floorplan  # noqa: E402
from pipeline.navigation.meshfile import load_floorplan_geojson  # noqa: E402
from pipeline.navigation.navmesh import build_navmesh  # noqa: E402
from pipeline.navigation.route import Router  # noqa: E402

MIN_OBSTACLE_M2 = 0.15  # obstacles at least this large must be covered (the rule)


def observations(bundle: Path, cache: Path) -> Observations:
    """The map's points with their rays, cached as npz beside the bundle."""
    if cache.is_file() and cache.stat().st_mtime >= (bundle / "model").stat().st_mtime:
        z = np.load(cache)
        return Observations(*(z[k] for k in ("points", "error_px", "track", "angle_deg",
                                             "cameras", "obs_point", "obs_cam")))  # fmt: skip
    import pycolmap

    obs = observations_from_reconstruction(pycolmap.Reconstruction(str(bundle / "model")))
    np.savez(cache, **obs.__dict__)
    return obs


def plan_quality(boundary, walk, ours_boundary, ours_walk) -> dict:
    inter = ours_walk.intersection(walk).area
    true_obst = boundary.difference(walk)
    our_obst = ours_boundary.difference(ours_walk)
    return {
        "walkable_iou": inter / ours_walk.union(walk).area,
        "walkable_precision": inter / ours_walk.area,
        "walkable_recall": inter / walk.area,
        "obstacle_iou": our_obst.intersection(true_obst).area / our_obst.union(true_obst).area,
    }


def obstacle_coverage(true_features: list[dict], ours_walk) -> list[dict]:
    """Per true obstacle: the share of its footprint that is not walkable."""
    out = []
    for f in true_features:
        g = shapely.geometry.shape(f["geometry"])
        if g.area < MIN_OBSTACLE_M2:
            continue
        covered = 1.0 - g.intersection(ours_walk).area / g.area
        out.append({"label": f["properties"].get("label"), "object": f["properties"].get("object"),
                    "area_m2": round(g.area, 3), "covered": round(covered, 3)})  # fmt: skip
    return out


def route_cases(router: Router, cases: list[dict], true_obstacles) -> list[dict]:
    shrunk = shapely.union_all([o.buffer(-0.05) for o, _ in true_obstacles])
    shapely.prepare(shrunk)
    from pipeline.navigation.route import RouteError

    out = []
    for c in cases:
        try:
            r = router.route(c["from"], c["to"])
        except RouteError as exc:  # a start or goal the plan puts off the walkable floor
            out.append({"id": c["id"], "ratio": None, "crosses_obstacle": False,
                        "partial": True, "error": str(exc)})  # fmt: skip
            continue
        s, g = np.array(c["from"])[[0, 2]], np.array(c["to"])[[0, 2]]
        plan = np.vstack([s, r.plan, g])
        length = r.length_m + r.snapped_m["from"] + r.snapped_m["to"]
        out.append({"id": c["id"], "ratio": round(length / c["length_m"], 5),
                    "crosses_obstacle": bool(shapely.LineString(plan).intersects(shrunk)),
                    "partial": bool(r.partial)})  # fmt: skip
    return out


def route_latency_ms(router: Router, cases: list[dict], repeat: int = 10) -> float:
    from pipeline.navigation.route import RouteError

    pairs = []
    for c in cases:
        try:
            router.route(c["from"], c["to"])
            pairs.append((c["from"], c["to"]))
        except RouteError:
            pass
    ms = []
    for _ in range(repeat):
        for a, b in pairs:
            t = time.perf_counter()
            router.route(a, b)
            ms.append((time.perf_counter() - t) * 1e3)
    return float(np.percentile(ms, 99))


def evaluate(
    scene: Path, bundle: Path, params: NavigationParams | None = None, rays: bool = True
) -> dict:
    """Build the floor plan of one mapped scene and score it against its ground truth;
    `rays=False`: from the precise points alone, without free-space carving."""
    p = params or NavigationParams()
    gt = scene / "ground_truth"
    truth = json.loads((gt / "floorplan.geojson").read_text())
    boundary, true_obstacles, true_walk = load_floorplan_geojson(truth)
    cases = json.loads((gt / "routes.json").read_text())
    # Cached beside the benchmark's other artefacts, never inside a map store.
    cache = ROOT / "data" / "navbench" / scene.name / "observations.npz"
    cache.parent.mkdir(parents=True, exist_ok=True)
    obs = observations(bundle, cache)
    t = time.perf_counter()
    if rays:
        fp = build_floorplan(obs.points, obs.cameras, p.floorplan, rays=Rays.of(obs),
                             precise=p.precise_mask(obs))  # fmt: skip
    else:
        m = p.precise_mask(obs)
        fp = build_floorplan(obs.points[m], obs.cameras, p.floorplan,
                             view_dirs=Rays.of(obs).view_dirs(obs.points, obs.cameras)[m])  # fmt: skip
    plan_s = time.perf_counter() - t
    mesh = build_navmesh(fp.walkable, p.navmesh)
    router = Router(mesh)
    q = plan_quality(boundary, true_walk, fp.boundary, fp.walkable)
    cov = obstacle_coverage([f for f in truth["features"] if f["properties"]["kind"] == "obstacle"],
                            fp.walkable)  # fmt: skip
    rc = route_cases(router, cases, true_obstacles)
    ratios = [c["ratio"] for c in rc if c["ratio"] is not None and not c["partial"]]
    worst_cov = min(cov, key=lambda c: c["covered"]) if cov else None
    return {
        "scene": scene.name,
        "photos_registered": len(obs.cameras),
        "points": len(obs.points),
        **{k: round(v, 4) for k, v in q.items()},
        "unknown_m2": round(float(fp.unknown.area), 2),
        "coverage_min": worst_cov["covered"] if worst_cov else None,
        "coverage_min_of": worst_cov["label"] if worst_cov else None,
        "obstacles_under_80pct": [c for c in cov if c["covered"] < 0.8],
        "crossing": sum(c["crosses_obstacle"] for c in rc),
        "crossing_ids": [c["id"] for c in rc if c["crosses_obstacle"]],
        "partial": sum(c["partial"] for c in rc),
        "max_ratio": round(max(ratios), 5),
        "mean_ratio": round(statistics.fmean(ratios), 5),
        "route_p99_ms": round(route_latency_ms(router, cases), 3),
        "floorplan_s": round(plan_s, 2),
        "coverage": cov,
        "stats": fp.stats,
        "_fp": fp,
        "_rc": rc,
    }


BEFORE_KEYS = ("walkable_iou", "walkable_precision", "obstacle_iou", "coverage_min", "unknown_m2",
               "crossing", "partial", "max_ratio", "mean_ratio", "route_p99_ms")  # fmt: skip

COLUMNS = [
    ("scene", "scene", "{}"),
    ("split", "split", "{}"),
    ("walkable_iou", "walk IoU", "{:.3f}"),
    ("walkable_precision", "walk prec", "{:.3f}"),
    ("obstacle_iou", "obst IoU", "{:.3f}"),
    ("coverage_min", "cov min", "{:.2f}"),
    ("unknown_m2", "unknown m2", "{:.1f}"),
    ("crossing", "crossing", "{}"),
    ("partial", "no route", "{}"),
    ("max_ratio", "worst", "{:.4f}"),
    ("mean_ratio", "mean", "{:.4f}"),
    ("route_p99_ms", "p99 ms", "{:.2f}"),
]


def table(rows: list[dict]) -> str:
    head = "  ".join(f"{name:>10s}" for _, name, _ in COLUMNS)
    lines = [head]
    for r in rows:
        cells = []
        for key, _, fmt in COLUMNS:
            v = r.get(key)
            cells.append(f"{'-' if v is None else fmt.format(v):>10s}")
        lines.append("  ".join(cells))
    return "\n".join(lines)


def worst(rows: list[dict]) -> dict:
    """The worst seed: most crossings, then the lowest obstacle IoU."""
    return min(rows, key=lambda r: (-r["crossing"], r["obstacle_iou"]))


def summary(rows: list[dict]) -> dict:
    def agg(key, fn):
        vals = [r[key] for r in rows if r.get(key) is not None]
        return round(fn(vals), 4) if vals else None

    return {
        "seeds": len(rows),
        "walkable_iou": {"mean": agg("walkable_iou", statistics.fmean), "min": agg("walkable_iou", min)},
        "walkable_precision": {"mean": agg("walkable_precision", statistics.fmean),
                               "min": agg("walkable_precision", min)},
        "obstacle_iou": {"mean": agg("obstacle_iou", statistics.fmean), "min": agg("obstacle_iou", min)},
        "coverage_min": agg("coverage_min", min),
        "crossing": sum(r["crossing"] for r in rows),
        "max_ratio": agg("max_ratio", max),
        "mean_ratio": {"mean": agg("mean_ratio", statistics.fmean), "max": agg("mean_ratio", max)},
        "route_p99_ms": agg("route_p99_ms", max),
        "worst_seed": worst(rows)["scene"] if rows else None,
    }  # fmt: skip


def plan_picture(row: dict, scene: Path, path: Path, px_per_m: float = 40.0) -> Path:
    """Top view of one seed's plan: walkable (white), unknown (blue hatch), our obstacles
    (grey), true obstacles (outlined; red where less than 80% covered), the route cases
    (red where they cross an obstacle)."""
    from PIL import Image, ImageDraw

    fp = row["_fp"]
    truth = json.loads((scene / "ground_truth/floorplan.geojson").read_text())
    minx, minz, maxx, maxz = fp.boundary.union(
        shapely.geometry.shape(truth["features"][0]["geometry"])
    ).bounds
    m = 0.5
    W = max(int((maxx - minx + 2 * m) * px_per_m), 640)
    H = int((maxz - minz + 2 * m) * px_per_m) + 40

    def px(coords):
        return [((x - minx + m) * px_per_m, (z - minz + m) * px_per_m + 40) for x, z in coords]

    def polys(g):
        for part in getattr(g, "geoms", [g]):
            if not part.is_empty and part.geom_type == "Polygon":
                yield part

    img = Image.new("RGB", (W, H), (200, 200, 205))
    d = ImageDraw.Draw(img)
    blocked = fp.boundary.difference(fp.walkable)
    for g in polys(blocked):
        d.polygon(px(g.exterior.coords), fill=(140, 130, 120))
        for r in g.interiors:
            d.polygon(px(r.coords), fill=(250, 250, 246))
    for g in polys(fp.walkable):
        d.polygon(px(g.exterior.coords), fill=(250, 250, 246))
        for r in g.interiors:
            d.polygon(px(r.coords), fill=(140, 130, 120))
    for g in polys(fp.unknown):
        d.polygon(px(g.exterior.coords), fill=(150, 180, 225))
        for r in g.interiors:
            d.polygon(px(r.coords), fill=(250, 250, 246))
    under = {c["label"] for c in row["obstacles_under_80pct"]}
    for f in truth["features"]:
        if f["properties"]["kind"] != "obstacle":
            continue
        g = shapely.geometry.shape(f["geometry"])
        bad = f["properties"].get("label") in under
        d.line(
            px(g.exterior.coords), fill=(220, 0, 0) if bad else (0, 110, 0), width=4 if bad else 2
        )
    cases = {c["id"]: c for c in json.loads((scene / "ground_truth/routes.json").read_text())}
    for rc in row["_rc"]:
        if rc["crosses_obstacle"]:
            c = cases[rc["id"]]
            d.line(px([c["from"][::2], c["to"][::2]]), fill=(230, 0, 0), width=1)
    d.text((8, 6), f"{row['scene']}: walkable IoU {row['walkable_iou']:.3f}, obstacle IoU "
                   f"{row['obstacle_iou']:.3f}, min coverage {row['coverage_min']}, "
                   f"crossing {row['crossing']}", fill=(0, 0, 0))  # fmt: skip
    d.text((8, 22), "green/red outline: true obstacle covered / < 80% covered; grey: not "
                    "walkable; blue: unknown; red line: a route case that crosses",
           fill=(0, 0, 0))  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path)
    return path
