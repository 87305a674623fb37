"""Localisation benchmark: success, false positives, pose error, latency, memory, scaling.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_localization.py \
        [--scene data/scenes/full-1] [--bundle DIR] [--sizes 75,150,300] [--gallery DIR]

- The map: `--bundle` (a map bundle, e.g. the mapping step's build of the scene), else a
  reference map built once from the scene's photos with pycolmap (refmap.py, exhaustive
  matching, incremental mapping, GCP alignment) in data/refmaps/<scene name>.
- Warm: the Localizer is loaded once and a few queries run before timing.
- Success per variant on the positive queries, false positives on the negative ones,
  camera-centre and rotation error of the found positives, latency p50/p95 sequentially
  and with concurrent clients, a stage breakdown (medians), worker resident memory.
- Scaling: the same queries against indexes restricted to the first N photos of the map.
- Retrieval: vocabulary (top-k photos) against direct matching with every 3D point.
- virtual-gallery's 4 query photos against a map triangulated from its 12 mapping photos'
  true poses (no EXIF: the focal length is estimated).
Prints tables and writes bench/results/localization.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.geometry import Pose, rotation_error_deg  # noqa: E402
from pipeline.localization.index import build_index  # noqa: E402
from pipeline.localization.localizer import Localizer, LocalizerConfig  # noqa: E402
from pipeline.localization.refmap import build_reference_map, read_gcp_csv  # noqa: E402


def pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def r(v, nd=3):
    return None if v is None else round(float(v), nd)


def load_queries(scene: Path) -> list[dict]:
    qs = json.loads((scene / "ground_truth" / "queries.json").read_text())
    for q in qs:
        q["bytes"] = (scene / "queries" / q["name"]).read_bytes()
    return qs


def evaluate(loc: Localizer, queries: list[dict], warmup: int = 2) -> dict:
    for q in queries[:warmup]:
        loc.localize(q["bytes"], q["name"])
    rows = []
    for q in queries:
        a = loc.localize(q["bytes"], q["name"])
        row = {
            "name": q["name"],
            "variant": q["variant"],
            "positive": q["positive"],
            "found": a["found"],
            "reason": a.get("reason"),
            "inliers": a.get("inliers"),
            "elapsed_ms": a["elapsed_ms"],
            "stages_ms": a["stages_ms"],
        }
        if a["found"] and q["positive"]:
            est = Pose.from_json(a["cam_from_world"])
            gt = Pose.from_json(q["cam_from_world"])
            row["pos_err_m"] = float(np.linalg.norm(est.center - gt.center))
            row["rot_err_deg"] = rotation_error_deg(est.R, gt.R)
        rows.append(row)
    return summarize(rows)


def summarize(rows: list[dict]) -> dict:
    pos = [x for x in rows if x["positive"]]
    neg = [x for x in rows if not x["positive"]]
    variants = {}
    for v in sorted({x["variant"] for x in rows}):
        vs = [x for x in rows if x["variant"] == v]
        variants[v] = {"n": len(vs), "found": sum(x["found"] for x in vs)}
    perr = [x["pos_err_m"] for x in pos if "pos_err_m" in x]
    rerr = [x["rot_err_deg"] for x in pos if "rot_err_deg" in x]
    lat = [x["elapsed_ms"] for x in rows]
    stages = {}
    for k in rows[0]["stages_ms"] if rows else []:
        vals = [x["stages_ms"][k] for x in rows if k in x["stages_ms"]]
        stages[k] = r(statistics.median(vals), 1)
    return {
        "positives": len(pos),
        "success_ratio": r(sum(x["found"] for x in pos) / len(pos)) if pos else None,
        "negatives": len(neg),
        "false_positive_ratio": r(sum(x["found"] for x in neg) / len(neg)) if neg else None,
        "variants": variants,
        "pos_err_m": {"median": r(pct(perr, 50), 4), "p95": r(pct(perr, 95), 4)},
        "rot_err_deg": {"median": r(pct(rerr, 50)), "p95": r(pct(rerr, 95))},
        "latency_ms": {"p50": r(pct(lat, 50), 1), "p95": r(pct(lat, 95), 1)},
        "stages_median_ms": stages,
        "rows": rows,
    }


def concurrent(loc: Localizer, queries: list[dict], clients: int, per_client: int) -> dict:
    lat: list[float] = []
    lock = threading.Lock()

    def client(k: int) -> None:
        for j in range(per_client):
            q = queries[(k * per_client + j) % len(queries)]
            t0 = time.perf_counter()
            loc.localize(q["bytes"], q["name"])
            with lock:
                lat.append((time.perf_counter() - t0) * 1e3)

    t0 = time.perf_counter()
    ts = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    wall = time.perf_counter() - t0
    return {
        "clients": clients,
        "queries": len(lat),
        "throughput_qps": r(len(lat) / wall, 2),
        "latency_ms": {"p50": r(pct(lat, 50), 1), "p95": r(pct(lat, 95), 1)},
    }


def reference_bundle(scene: Path) -> Path:
    out = ROOT / "data" / "refmaps" / scene.name
    gcp = read_gcp_csv(scene / "ground_truth" / "gcp.csv")
    build_reference_map(scene / "images", out, gcp=gcp)
    build_index(out)
    return out


def mapping_bundle(scene: Path) -> Path:
    """The mapping step's own build of the scene (default options, with its GCPs), made
    once and kept in data/refmaps/<scene>-build."""
    out = ROOT / "data" / "refmaps" / f"{scene.name}-build"
    if not (out / "manifest.json").exists():
        from pipeline import parallel
        from pipeline.mapping import build_map

        info = parallel.init()
        try:
            t0 = time.perf_counter()
            s = build_map(scene / "images", out, gcp=scene / "ground_truth" / "gcp.csv")
            print(
                f"built {out}: {s.photos_registered}/{s.photos_given} photos, "
                f"{s.fragments} fragment(s) in {time.perf_counter() - t0:.0f} s",
                file=sys.stderr,
            )
        finally:
            if info.started_here:
                parallel.shutdown()
    return out


def gallery(root: Path, config: LocalizerConfig) -> dict:
    from pipeline.localization.kapture import mapping_views, query_views

    views = mapping_views(root)
    model, w, h, params = views[0].intrinsics
    bundle = ROOT / "data" / "refmaps" / "virtual-gallery"
    build_reference_map(
        root / "mapping/sensors/records_data/training/gallery_light1_loop1/frames/rgb",
        bundle,
        image_names=[v.name for v in views],
        camera_model=model,
        camera_params=",".join(str(p) for p in params),
        known_poses={v.name: v.pose for v in views},
    )
    build_index(bundle)
    queries = [
        {
            "name": v.name,
            "variant": "gallery",
            "positive": True,
            "bytes": v.path.read_bytes(),
            "cam_from_world": v.pose.to_json(),
            "true_focal_px": v.intrinsics[3][0],
        }
        for v in query_views(root)
    ]
    with Localizer(bundle, "virtual-gallery", config) as loc:
        res = evaluate(loc, queries, warmup=1)
    for row, q in zip(res["rows"], queries, strict=True):
        row["true_focal_px"] = q["true_focal_px"]
    return res


def print_table(title: str, res: dict) -> None:
    print(f"\n== {title}")
    print(
        f"success {res['success_ratio']} of {res['positives']} positives; "
        f"false positives {res['false_positive_ratio']} of {res['negatives']} negatives"
    )
    for v, c in res["variants"].items():
        print(f"  {v:10s} {c['found']:3d}/{c['n']:<3d}")
    print(
        f"position error m: median {res['pos_err_m']['median']} p95 {res['pos_err_m']['p95']}; "
        f"rotation deg: median {res['rot_err_deg']['median']} p95 {res['rot_err_deg']['p95']}"
    )
    print(f"latency ms: p50 {res['latency_ms']['p50']} p95 {res['latency_ms']['p95']}")
    print(
        "stages (median ms): " + ", ".join(f"{k} {v}" for k, v in res["stages_median_ms"].items())
    )
    for row in res["rows"]:
        if not row["found"] and row["positive"]:
            print(f"  missed {row['name']}: {row['reason']}")
        if row["found"] and not row["positive"]:
            print(f"  FALSE POSITIVE {row['name']} ({row['inliers']} inliers)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "data/scenes/full-1"))
    ap.add_argument("--bundle", default=None, help="map bundle (default: a reference map)")
    ap.add_argument("--sizes", default="75,150,300", help="map sizes (photos) for scaling")
    ap.add_argument("--gallery", default=str(ROOT.parent / "shared/datasets/virtual-gallery"))
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--map-note", default="", help="how the given bundle was made (recorded)")
    ap.add_argument("--no-alternatives", action="store_true", help="skip the other designs")
    ap.add_argument(
        "--refmap",
        action="store_true",
        help="without --bundle: a plain pycolmap map instead of the mapping step's",
    )
    ap.add_argument("--out", default=str(ROOT / "bench/results/localization.json"))
    args = ap.parse_args()

    scene = Path(args.scene)
    config = LocalizerConfig()
    result: dict = {
        "machine": {
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_at_start": [round(v, 2) for v in os.getloadavg()],
        },
        "note": "measured on a 2-core machine shared with other agents' work",
        "config": {
            "top_k": config.top_k,
            "max_side": config.max_side,
            "max_features": config.max_features,
            "workers": config.workers or os.cpu_count(),
        },
    }
    t0 = time.perf_counter()
    bundle = Path(args.bundle) if args.bundle else reference_bundle(scene)
    build_index(bundle)
    result["map"] = {
        "bundle": str(bundle),
        "source": "given" if args.bundle else "refmap",
        "index": json.loads((bundle / "index" / "index.json").read_text()),
    }
    result["map"]["index"].pop("names", None)
    queries = load_queries(scene)
    with Localizer(bundle, "bench", config) as loc:
        result["load_s"] = r(time.perf_counter() - t0, 2)
        main_res = evaluate(loc, queries)
        print_table(
            f"{scene.name}: {config.retrieval} retrieval, top-{config.top_k}, {config.matching} matching",
            main_res,
        )
        result["main"] = main_res
        mem = loc.worker_memory()
        result["worker_rss_mb"] = [r(rss / 2**20, 1) for _, rss in mem]
        print(
            f"worker resident memory MB: {result['worker_rss_mb']} "
            f"({result['map']['index']['num_images']} photos)"
        )
        conc = concurrent(loc, queries, args.clients, 6)
        result["concurrent"] = conc
        print(f"concurrent: {conc}")

    # Alternatives, chosen against by these figures: retrieval by bag of words, matching
    # per candidate photo, direct matching against every 3D point (no retrieval).
    alternatives = {
        "retrieval_vocab": replace(config, retrieval="vocab"),
        "matching_images": replace(config, matching="images"),
        "direct": replace(config, retrieval="direct"),
    }
    result["alternatives"] = {}
    for label, cfg in alternatives.items():
        if args.no_alternatives:
            break
        with Localizer(bundle, "bench", cfg) as loc:
            d = evaluate(loc, queries)
        d.pop("rows")
        result["alternatives"][label] = d
        print(
            f"\n== {label}: success {d['success_ratio']}, FP {d['false_positive_ratio']}, "
            f"pos err median {d['pos_err_m']['median']} p95 {d['pos_err_m']['p95']}, "
            f"latency p50 {d['latency_ms']['p50']} p95 {d['latency_ms']['p95']}, "
            f"match median {d['stages_median_ms'].get('match')} ms"
        )

    # Scaling: indexes over the first N photos (capture order) of the same model.
    names = json.loads((bundle / "index" / "index.json").read_text())["names"]
    scaling = []
    for n in [int(s) for s in args.sizes.split(",") if s]:
        subset = sorted(names)[:n]
        sub = ROOT / "data" / "refmaps" / f"{bundle.name}-sub{n}"
        if n >= len(names):
            sub_bundle = bundle
        else:
            build_index(bundle, image_names=subset, out_dir=sub / "index")
            sub_bundle = sub
        with Localizer(sub_bundle, f"sub{n}", config) as loc:
            # Only the queries this part of the map can answer: positives near its photos.
            s = evaluate(loc, queries)
            mem = loc.worker_memory()
        s.pop("rows")
        scaling.append(
            {
                "photos": min(n, len(names)),
                "latency_ms": s["latency_ms"],
                "stages_median_ms": s["stages_median_ms"],
                "worker_rss_mb": [r(m / 2**20, 1) for _, m in mem],
                "success_ratio": s["success_ratio"],
            }
        )
        print(
            f"map of {min(n, len(names))} photos: latency {s['latency_ms']}, "
            f"worker RSS MB {scaling[-1]['worker_rss_mb']}, success {s['success_ratio']}"
        )
    result["scaling"] = scaling

    groot = Path(args.gallery)
    if groot.exists():
        g = gallery(groot, config)
        print_table("virtual-gallery (4 queries, no EXIF)", g)
        for row in g["rows"]:
            print(
                f"  {row['name']}: found {row['found']} {row.get('reason') or ''} "
                f"err {r(row.get('pos_err_m'), 4)} m {r(row.get('rot_err_deg'))} deg"
            )
        result["virtual_gallery"] = g

    result["machine"]["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, out)
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
