"""Maps of several floors (issue 19), from the project's own reconstruction:

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_floors.py --seeds 1-2

Per seed, the two-storey building (`indoornav scene generate --size small --floors 2`,
docs/scene.md) is rendered (reused when present), mapped with its GCPs by the mapping
pipeline (`build_map`, reused when present) and its navigation built (levels found from
the camera heights, docs/navigation.md "Floors"). Reported:

- mapping: photos in the largest model, models, metric, camera-centre error against the
  truth (the map is in the world frame through its GCPs);
- levels: how many were found, each floor's height against the truth, the share of
  photos given the right level (photos on the stairs, which belong to no level, left out);
  the stairs found from the photos' track (its feet against the true stair's ends);
- per level: walkable IoU and precision, obstacle IoU, the least covered true obstacle of
  0.15 m^2 or more (bench/navigation_seeds);
- routes: every route case of the scene (on one floor and across floors), its length
  against the true shortest (walked legs plus the connector's own length; a lift's wait
  is a cost, not a distance), whether a leg crosses a true obstacle of its floor shrunk by
  5 cm (the last metre before a stair foot is on the stairs and left out), and the same
  cases with `avoid: ["stairs"]` once an operator has set the lift (its doors from the
  truth, as an operator would place them): none of those may use the stairs;
- queries: every positive query photo localised, its level right, within 0.5 m.
Writes bench/results/floors.json (or --out) and a picture of each level's plan.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.navigation_scenes import parse_seeds  # noqa: E402
from bench.navigation_seeds import obstacle_coverage, plan_quality  # noqa: E402
from pipeline.geometry import Pose  # noqa: E402
from pipeline.navigation.levels import Connector  # noqa: E402
from pipeline.navigation.meshfile import LEVELS  # noqa: E402

STAIR_END_M = 1.0  # a leg's last metre before a stair foot is on the stairs' footprint


def prepare(seed: int, work: Path) -> tuple[Path, Path, float]:
    """The scene and its map bundle (made once); the build's wall seconds (0 if reused)."""
    from pipeline.mapping import build_map
    from pipeline.scene.generate import generate

    scene = ROOT / "data" / "scenes" / f"building-{seed}"
    generate(scene, seed=seed, size="small", floors=2)
    bundle = work / f"building-{seed}" / "map"
    t = 0.0
    if not (bundle / "model").is_dir():
        t0 = time.perf_counter()
        build_map(scene / "images", bundle, gcp=scene / "ground_truth" / "gcp.csv")
        t = time.perf_counter() - t0
    return scene, bundle, t


def _level_truth(truth: dict, level: int):
    feats = [f for f in truth["features"] if f["properties"].get("level", 0) == level]
    geom = {k: [shapely.geometry.shape(f["geometry"]) for f in feats if f["properties"]["kind"] == k]
            for k in ("boundary", "walkable", "obstacle")}  # fmt: skip
    obst = [f for f in feats if f["properties"]["kind"] == "obstacle"]
    return geom["boundary"][0], shapely.union_all(geom["walkable"]), obst


def _crosses(plan: np.ndarray, obstacles, feet: list[tuple[float, float]]) -> bool:
    """Whether a leg's plan path crosses a true obstacle, shrunk 5 cm, away from the
    connector feet it starts or ends at."""
    if len(plan) < 2 or obstacles.is_empty:
        return False
    line = shapely.LineString(plan)
    for f in feet:
        line = line.difference(shapely.Point(f).buffer(STAIR_END_M))
    return bool(line.intersects(obstacles))


def evaluate(seed: int, scene: Path, bundle: Path, build_s: float) -> dict:
    from pipeline import mapbundle
    from pipeline.localization.localizer import Localizer, LocalizerConfig
    from pipeline.navigation.build import build_navigation
    from pipeline.navigation.service import Navigation

    gt = scene / "ground_truth"
    truth = json.loads((gt / "floorplan.geojson").read_text())
    shots = {x["name"]: x for x in json.loads((gt / "images.json").read_text())}
    meta = json.loads((gt / "scene.json").read_text())
    b = mapbundle.load(bundle)
    rec = b.reconstruction()
    placed = {im.name: np.asarray(im.projection_center()) for im in rec.images.values()
              if im.has_pose}  # fmt: skip
    err = np.array([np.linalg.norm(c - shots[n]["position"]) for n, c in placed.items()])
    nav_dir = bundle.parent / "nav-bundle"
    t0 = time.perf_counter()
    build_navigation(nav_dir, source=bundle)
    nav_s = time.perf_counter() - t0
    levels = json.loads((nav_dir / LEVELS).read_text()) if (nav_dir / LEVELS).is_file() else None
    row: dict = {
        "seed": seed,
        "photos": len(shots),
        "registered": len(placed),
        "models": 1 + len(b.report.get("other_fragments") or []),
        "metric": bool(b.stats.get("metric")),
        "build_s": round(build_s, 1),
        "navigation_s": round(nav_s, 2),
        "camera_error_median_m": round(float(np.median(err)), 4),
        "camera_error_p95_m": round(float(np.percentile(err, 95)), 4),
        "levels_found": len(levels["levels"]) if levels else 1,
    }
    true_floors = meta["levels"]
    if levels:
        row["floor_error_m"] = [round(e["floor_y"] - true_floors[e["level"]], 3)
                                for e in levels["levels"]]  # fmt: skip
    nav = Navigation.load(nav_dir, version="bench")
    # Each photo's level as the navigation sees it (its camera height), against the truth.
    right = [nav.level_at(c) == shots[n]["level"] for n, c in placed.items()
             if shots[n]["segment"] != "stairs_up"]  # fmt: skip
    row["photo_level_right"] = round(float(np.mean(right)), 4)
    true_stairs = next(c for c in meta["connectors"] if c["kind"] == "stairs")
    stairs = [c for c in nav.connectors if c.kind == "stairs"]
    row["stairs_found"] = len(stairs)
    if stairs:
        s = stairs[0]
        row["stair_feet_off_m"] = [
            round(float(np.hypot(*np.subtract(s.foot_a, true_stairs["bottom"][::2]))), 3),
            round(float(np.hypot(*np.subtract(s.foot_b, true_stairs["top"][::2]))), 3),
        ]
    # Per level: the plan against the truth.
    per_level = []
    obstacles = {}
    for k in nav.levels:
        boundary, walk, obst = _level_truth(truth, k)
        fl = nav.floors[k]
        q = plan_quality(boundary, walk, fl.boundary, fl.walkable)
        cov = obstacle_coverage(obst, fl.walkable)
        worst = min(cov, key=lambda c: c["covered"]) if cov else None
        per_level.append({"level": k, **{n: round(v, 4) for n, v in q.items()},
                          "coverage_min": worst["covered"] if worst else None,
                          "coverage_min_of": worst["label"] if worst else None,
                          "under_80pct": [c for c in cov if c["covered"] < 0.8]})  # fmt: skip
        obstacles[k] = shapely.union_all(
            [shapely.geometry.shape(f["geometry"]).buffer(-0.05) for f in obst]
        )
        shapely.prepare(obstacles[k])
    row["per_level"] = per_level
    # Routes, then the same with the lift set by an operator and the stairs avoided.
    cases = json.loads((gt / "routes.json").read_text())
    row["routes"] = _routes(nav, cases, obstacles, avoid=False)
    lift = next(c for c in meta["connectors"] if c["kind"] == "lift")
    doc = json.loads((nav_dir / LEVELS).read_text())
    op = Connector.lift(0, 1, tuple(lift["foot_a"]), nav.floor_y, tuple(lift["foot_b"]), id="lift0")
    doc["connectors"] = [c for c in doc["connectors"] if c.get("kind") != "lift"] + [op.to_json()]
    (nav_dir / LEVELS).write_text(json.dumps(doc, indent=2))
    nav_lift = Navigation.load(nav_dir, version="bench-lift")
    row["routes_avoiding_stairs"] = _routes(nav_lift, cases, obstacles, avoid=True)
    # Queries.
    qs = [q for q in json.loads((gt / "queries.json").read_text()) if q["positive"]]
    found, level_ok, near, errs = 0, 0, 0, []
    with Localizer(bundle, "bench", LocalizerConfig(workers=2)) as lz:
        for q in qs:
            a = lz.localize((scene / "queries" / q["name"]).read_bytes(), q["name"])
            if not a["found"]:
                continue
            found += 1
            e = float(np.linalg.norm(Pose.from_json(a["cam_from_world"]).center - q["position"]))
            errs.append(e)
            near += e < 0.5
            level_ok += a.get("level") == q["level"]
    row["queries"] = {"positive": len(qs), "found": found, "level_right": level_ok,
                      "within_0_5m": near,
                      "error_median_m": round(statistics.median(errs), 4) if errs else None}  # fmt: skip
    row["_nav"] = nav
    return row


def _routes(nav, cases: list[dict], obstacles: dict, avoid: bool) -> dict:
    from pipeline.navigation.route import RouteError

    rows = []
    for c in cases:
        want = c.get("avoid_stairs") if avoid else c
        if avoid and want is None:
            want = c  # a case on one floor: the same route
        try:
            nr = nav.route(c["from"], c["to"], avoid=["stairs"] if avoid else [])
        except RouteError as exc:
            rows.append({"id": c["id"], "error": str(exc)})
            continue
        legs = nr.legs or [(nav.level_at(c["from"]), nr.plan)]
        kinds = [ch["action"] for ch in nr.changes]
        ends = [f for cn in nr.connectors for f in (cn.foot_a, cn.foot_b)]
        walked = sum(float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) for _, p in legs)
        # What is walked or ridden: a stair's track length, a lift's height (not its wait).
        ride = sum(abs(nav.floor_y[cn.level_b] - nav.floor_y[cn.level_a]) if cn.kind == "lift"
                   else cn.length_m for cn in nr.connectors)  # fmt: skip
        crossing = any(_crosses(p, obstacles[lv], ends) for lv, p in legs)
        rows.append({"id": c["id"], "levels": c["levels"], "ratio": round((walked + ride) / want["length_m"], 4),
                     "crossing": crossing, "changes": kinds, "partial": bool(nr.route.partial),
                     "avoid_failed": bool(nr.avoid_failed)})  # fmt: skip
    ok = [r for r in rows if "ratio" in r]
    across = [r for r in ok if r["levels"][0] != r["levels"][1]]
    return {
        "cases": len(rows),
        "answered": len(ok),
        "crossing": sum(r["crossing"] for r in ok),
        "ratio_max": max(r["ratio"] for r in ok) if ok else None,
        "ratio_mean": round(statistics.fmean(r["ratio"] for r in ok), 4) if ok else None,
        "across_ratio_max": max((r["ratio"] for r in across), default=None),
        "using_stairs": sum(any(k.startswith("stairs") for k in r["changes"]) for r in ok),
        "rows": rows,
    }


def picture(row: dict, scene: Path, out: Path) -> Path:
    """Each level's plan side by side: walkable (white), not walkable (grey), the true
    obstacles outlined (red where less than 80% covered), the stairs' feet (purple)."""
    from PIL import Image, ImageDraw

    nav = row["_nav"]
    truth = json.loads((scene / "ground_truth/floorplan.geojson").read_text())
    s, m = 40.0, 0.5
    tiles = []
    for k in nav.levels:
        fl = nav.floors[k]
        minx, minz, maxx, maxz = fl.boundary.bounds
        W, H = int((maxx - minx + 2 * m) * s), int((maxz - minz + 2 * m) * s) + 24

        def px(coords, minx=minx, minz=minz):
            return [((x - minx + m) * s, (z - minz + m) * s + 24) for x, z in coords]

        img = Image.new("RGB", (W, H), (200, 200, 205))
        d = ImageDraw.Draw(img)
        for g in getattr(fl.boundary, "geoms", [fl.boundary]):
            d.polygon(px(g.exterior.coords), fill=(140, 130, 120))
        for g in getattr(fl.walkable, "geoms", [fl.walkable]):
            d.polygon(px(g.exterior.coords), fill=(250, 250, 246))
            for r in g.interiors:
                d.polygon(px(r.coords), fill=(140, 130, 120))
        lvl = next(p for p in row["per_level"] if p["level"] == k)
        under = {c["label"] for c in lvl["under_80pct"]}
        for f in truth["features"]:
            p = f["properties"]
            if p.get("level", 0) != k or p["kind"] != "obstacle":
                continue
            g = shapely.geometry.shape(f["geometry"])
            bad = p.get("label") in under
            d.line(px(g.exterior.coords), fill=(220, 0, 0) if bad else (0, 110, 0), width=2)
        for c in nav.connectors:
            if k in (c.level_a, c.level_b):
                ((x, y),) = px([c.foot(k)])
                d.rectangle([x - 6, y - 6, x + 6, y + 6], fill=(130, 60, 170))
        d.text((6, 5), f"level {k}: walkable IoU {lvl['walkable_iou']:.3f}, obstacle IoU "
                       f"{lvl['obstacle_iou']:.3f}, least covered {lvl['coverage_min']}",
               fill=(0, 0, 0))  # fmt: skip
        tiles.append(img)
    sheet = Image.new("RGB", (sum(t.width for t in tiles) + 10 * (len(tiles) - 1),
                              max(t.height for t in tiles)), (255, 255, 255))  # fmt: skip
    x = 0
    for t in tiles:
        sheet.paste(t, (x, 0))
        x += t.width + 10
    out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="1-2")
    ap.add_argument("--work", default=str(ROOT / "data" / "floorbench"))
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "floors.json"))
    args = ap.parse_args(argv)
    work = Path(args.work)
    rows = []
    for seed in parse_seeds(args.seeds):
        load = os.getloadavg()[0]
        scene, bundle, build_s = prepare(seed, work)
        row = evaluate(seed, scene, bundle, build_s)
        row["load_at_start"] = round(load, 2)
        pic = picture(row, scene, Path(args.out).with_suffix("") / f"building-{seed}.png")
        row["picture"] = str(pic.relative_to(ROOT)) if pic.is_relative_to(ROOT) else str(pic)
        rows.append(row)
        r, a = row["routes"], row["routes_avoiding_stairs"]
        q = row["queries"]
        print(f"building-{seed}: {row['registered']}/{row['photos']} in {row['models']} model(s), "
              f"metric {row['metric']}, camera error {row['camera_error_median_m']:.3f} / "
              f"{row['camera_error_p95_m']:.3f} m; levels {row['levels_found']} "
              f"(floors off {row.get('floor_error_m')} m), photos' level right "
              f"{row['photo_level_right']:.3f}, stairs {row['stairs_found']} "
              f"(feet off {row.get('stair_feet_off_m')} m)")  # fmt: skip
        for p in row["per_level"]:
            print(f"  level {p['level']}: walkable IoU {p['walkable_iou']:.3f} precision "
                  f"{p['walkable_precision']:.3f}, obstacle IoU {p['obstacle_iou']:.3f}, least "
                  f"covered {p['coverage_min']} ({p['coverage_min_of']})")  # fmt: skip
        print(
            f"  routes: {r['answered']}/{r['cases']} answered, {r['crossing']} crossing, worst "
            f"{r['ratio_max']} (across floors {r['across_ratio_max']}), mean {r['ratio_mean']}"
        )
        print(f"  avoiding stairs: {a['answered']}/{a['cases']}, {a['using_stairs']} using stairs, "
              f"{a['crossing']} crossing, worst {a['ratio_max']}")  # fmt: skip
        print(f"  queries: {q['found']}/{q['positive']} found, level right {q['level_right']}, "
              f"within 0.5 m {q['within_0_5m']}, median {q['error_median_m']} m")  # fmt: skip
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean = [{k: v for k, v in row.items() if not k.startswith("_")} for row in rows]
    out.write_text(json.dumps({"seeds": clean}, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
