"""Localisation benchmark: success, false positives, pose error, latency, memory, scaling.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_localization.py \
        [--scene data/scenes/full-1] [--bundle DIR] [--sizes 75,150,300] [--gallery DIR]
    RAY_AUTH_MODE=disabled nice .venv/bin/python bench/bench_localization.py --seeds 1-10 \
        [--synth novel_dark,novel_bright,novel_blur,noexif] [--noexif-from mapping] \
        [--out bench/results/localization_seeds.json]
    RAY_AUTH_MODE=disabled nice .venv/bin/python bench/bench_localization.py --datasets \
        [--sets tum-fr3-office,virtual-gallery,strecha-fountain-p11] \
        [--out bench/results/localization_datasets.json]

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

`--seeds`: success per query variant over many rooms nobody tuned on, the `varied` scenes
(data/scenes/varied-N) and their maps (data/navbench/varied-N/map), both made by
bench/navigation_scenes.py; only seeds whose map is complete (map_summary.json) are used,
nothing is rendered or mapped here. The rendered variants are single effects; besides them,
variants synthesized from the positives of a rendered one by image-space changes that leave
the true pose as it was (`--synth`, a comma list, default all of them; '' none):

- `novel_dark`: the new viewpoints (`novel`) underexposed: linear intensity (sRGB decoded
  with gamma 2.2) x 0.35, plus mild sensor noise (shot and read noise, in linear light).
- `novel_bright`: the new viewpoints overexposed: linear intensity x 2.2, highlights clipped.
- `novel_blur`: the new viewpoints motion-blurred: a 15 px line kernel (in the photo's own
  pixels, in linear light) in a direction drawn per query.
- `noexif`: the `--noexif-from` positives (default the mapping ones) with their Exif segment
  cut out (same pixels; the focal length is estimated).

The `novel_*` photos are encoded again as JPEG with the original's quantization tables and
chroma subsampling, and keep the original's Exif APP1 segment byte for byte (the focal prior
and orientation as they were). Randomness (noise, blur direction) is seeded from the variant
and the query's name, so every run synthesizes the same bytes. These are the issue's hard
case: darker/brighter or blurred photos from new angles together.

Per seed and variant: found, found within 0.5 m of the true centre (median error), wrong
answers (found, further off), false positives (found on a negative), latency p50/p95; over
the seeds: pooled rate, mean and worst seed's rate. Writes
bench/results/localization_seeds.json.

`--datasets`: the real photo sets in ../shared/datasets (each skipped when absent):
tum-fr3-office (17 PNG, its published PINHOLE intrinsics, no ground truth), virtual-gallery
(the 12 mapping photos, true centres as bench/bench_mapping.py reads them) and
strecha-fountain-p11 (11 JPEG 3072x2048, measured cameras in gt_dense_cameras). Per set: the
full map of all photos (registered, fragments), then leave-one-out: for each registered
photo a map of all the others, a Localizer on it, the left-out photo localised; a found
centre goes into the reference frame (the ground truth, else the full map) by the
similarity fitted on the camera centres both share, and its error is the distance to the
reference centre, also divided by the scene size (SCENE_SIZE); the rotation error after
the rotation fitted on the shared cameras' rotations (rotation_alignment). A photo not localised is a row with found false and the reason. Writes
bench/results/localization_datasets.json.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import mapbundle, parallel  # noqa: E402
from pipeline.exif import _jpeg_segments  # noqa: E402
from pipeline.geometry import Pose, rotation_error_deg  # noqa: E402
from pipeline.localization.index import build_index  # noqa: E402
from pipeline.localization.localizer import Localizer, LocalizerConfig  # noqa: E402
from pipeline.localization.refmap import build_reference_map, read_gcp_csv  # noqa: E402
from pipeline.mapping import BuildOptions, build_map  # noqa: E402
from pipeline.mapping.database import CameraSpec  # noqa: E402
from pipeline.mapping.georef import camera_centres, umeyama  # noqa: E402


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


def config_record(config: LocalizerConfig) -> dict:
    """The Localizer settings a result was measured with."""
    return {
        "retrieval": config.retrieval,
        "matching": config.matching,
        "top_k": config.top_k,
        "max_side": config.max_side,
        "max_features": config.max_features,
        "workers": config.workers or os.cpu_count(),
        "guided": asdict(config.guided),
    }


def write_result(result: dict, out: Path) -> None:
    """The results as JSON at `out`, replaced whole (never half written)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, out)
    print(f"\nwrote {out}")


# --seeds: many varied rooms ------------------------------------------------------------

CORRECT_M = 0.5  # a found positive further than this from the true centre is wrong


def without_exif(data: bytes) -> bytes:
    """The JPEG without its Exif APP1 segment (the pixels byte for byte)."""
    for marker, start, end in _jpeg_segments(data):
        if marker == 0xE1 and data[start + 4 : start + 10] == b"Exif\x00\x00":
            return data[:start] + data[end:]
    return data


def exif_segment(data: bytes) -> bytes:
    """The JPEG's Exif APP1 segment (marker and length included), b"" without one."""
    for marker, start, end in _jpeg_segments(data):
        if marker == 0xE1 and data[start + 4 : start + 10] == b"Exif\x00\x00":
            return data[start:end]
    return b""


def with_exif_segment(data: bytes, app1: bytes) -> bytes:
    """The JPEG `data` with `app1` (a whole Exif APP1 segment) in place of its own, after
    SOI and a JFIF APP0 as readers expect."""
    data = without_exif(data)
    if not app1:
        return data
    segs = _jpeg_segments(data)
    at = segs[0][2] if segs and segs[0][0] == 0xE0 else 2
    return data[:at] + app1 + data[at:]


# Synthesized exposure and blur (the `novel_*` variants).
GAMMA = 2.2  # sRGB <-> linear light, near enough
DARK_GAIN = 0.35  # about -1.5 EV
DARK_SHOT = 1e-3  # shot-noise variance per unit of linear intensity
DARK_READ = 2e-3  # read-noise standard deviation, linear
BRIGHT_GAIN = 2.2  # about +1.1 EV; what passes 1.0 clips
BLUR_PX = 15  # motion-blur line length in the photo's pixels


def re_encoded(data: bytes, change: Callable[[np.ndarray], np.ndarray]) -> bytes:
    """The JPEG with `change` applied to its pixels in linear light (float HxWx3 in [0, 1],
    stored orientation), encoded again with the original's quantization tables and chroma
    subsampling and the original's Exif APP1 segment."""
    from PIL import Image, JpegImagePlugin

    with Image.open(io.BytesIO(data)) as im:
        qtables, sampling = im.quantization, JpegImagePlugin.get_sampling(im)
        rgb = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    lin = np.clip(change(rgb**GAMMA), 0.0, 1.0)
    pixels = np.round(255.0 * lin ** (1.0 / GAMMA)).astype(np.uint8)
    out = io.BytesIO()
    kw = {"subsampling": sampling} if sampling >= 0 else {}
    Image.fromarray(pixels, "RGB").save(out, "JPEG", qtables=qtables, **kw)
    return with_exif_segment(out.getvalue(), exif_segment(data))


def darker(data: bytes, rng: np.random.Generator) -> bytes:
    """Underexposed by DARK_GAIN, with shot and read noise."""

    def change(lin: np.ndarray) -> np.ndarray:
        lin = lin * DARK_GAIN
        sd = np.sqrt(DARK_SHOT * lin + DARK_READ**2)
        return lin + sd * rng.standard_normal(lin.shape, dtype=np.float32)

    return re_encoded(data, change)


def brighter(data: bytes, rng: np.random.Generator) -> bytes:
    """Overexposed by BRIGHT_GAIN, the highlights clipped (re_encoded clips at 1)."""
    return re_encoded(data, lambda lin: lin * BRIGHT_GAIN)


def motion_blurred(data: bytes, rng: np.random.Generator) -> bytes:
    """Blurred along a BLUR_PX line (anti-aliased) at an angle drawn from `rng`."""
    import cv2

    theta = rng.uniform(0.0, np.pi)
    size = BLUR_PX + 2 if BLUR_PX % 2 else BLUR_PX + 1  # odd, the line fits
    c, half = size // 2, (BLUR_PX - 1) / 2
    dx, dy = half * np.cos(theta), half * np.sin(theta)
    sub = 16  # cv2.line's fractional bits: 4
    kernel = np.zeros((size, size), np.float32)
    p0 = (round((c - dx) * sub), round((c - dy) * sub))
    p1 = (round((c + dx) * sub), round((c + dy) * sub))
    cv2.line(kernel, p0, p1, 1.0, 1, cv2.LINE_AA, shift=4)
    kernel /= kernel.sum()
    return re_encoded(
        data, lambda lin: cv2.filter2D(lin, -1, kernel, borderType=cv2.BORDER_REFLECT)
    )


def derived_queries(
    queries: list[dict],
    base: str,
    variant: str,
    transform: Callable[[bytes, np.random.Generator], bytes],
) -> list[dict]:
    """The positives of `base` once more, their bytes through `transform`, as `variant`
    (the same true pose). Named <stem>_<variant without "<base>_">.<ext>; `transform`'s
    generator is seeded from the variant and the query's name."""
    out = []
    suffix = variant.removeprefix(f"{base}_")
    for q in queries:
        if q["variant"] == base and q["positive"]:
            seed = hashlib.sha256(f"{variant}/{q['name']}".encode()).digest()
            rng = np.random.default_rng(int.from_bytes(seed[:8], "big"))
            stem, _, ext = q["name"].rpartition(".")
            out.append(
                {
                    **q,
                    "name": f"{stem}_{suffix}.{ext}",
                    "variant": variant,
                    "derived_from": q["name"],
                    "bytes": transform(q["bytes"], rng),
                }
            )
    return out


# variant -> (base variant, transform, what it is); noexif's base is --noexif-from.
SYNTH: dict[str, tuple[str | None, Callable[[bytes, np.random.Generator], bytes], str]] = {
    "novel_dark": (
        "novel",
        darker,
        f"linear intensity x {DARK_GAIN} (gamma {GAMMA}), shot noise variance "
        f"{DARK_SHOT} x intensity, read noise sd {DARK_READ}; JPEG, original Exif",
    ),
    "novel_bright": (
        "novel",
        brighter,
        f"linear intensity x {BRIGHT_GAIN} (gamma {GAMMA}), clipped; JPEG, original Exif",
    ),
    "novel_blur": (
        "novel",
        motion_blurred,
        f"motion blur, {BLUR_PX} px line kernel in linear light, direction seeded per "
        "query; JPEG, original Exif",
    ),
    "noexif": (None, lambda data, rng: without_exif(data), "Exif APP1 segment cut out"),
}


def synth_spec(args) -> dict[str, str]:
    """The selected synthesized variants: name -> base variant."""
    names = [v.strip() for v in args.synth.split(",") if v.strip()]
    if args.synth.strip() == "all":
        names = list(SYNTH)
    unknown = [v for v in names if v not in SYNTH]
    if unknown:
        raise SystemExit(f"--synth: unknown {unknown}; known: {', '.join(SYNTH)}")
    if not args.noexif_from and "noexif" in names:
        names.remove("noexif")  # --noexif-from '': none, as before --synth
    return {v: SYNTH[v][0] or args.noexif_from for v in names}


def synthesized(queries: list[dict], spec: dict[str, str]) -> list[dict]:
    out = []
    for variant, base in spec.items():
        out += derived_queries(queries, base, variant, SYNTH[variant][1])
    return out


class Recorder:
    """The Localizer as evaluate() calls it, keeping each query's last whole answer (its
    diagnostics: evaluate's rows keep only the reason and the inliers)."""

    def __init__(self, loc: Localizer):
        self.loc = loc
        self.answers: dict[str, dict] = {}

    def localize(self, image_bytes: bytes, name: str | None = None) -> dict:
        a = self.loc.localize(image_bytes, name)
        self.answers[name or ""] = a
        return a


def variant_stats(rows: list[dict]) -> dict:
    """Success of one variant's rows (positives or negatives). `rate`: found within
    CORRECT_M of the true centre for positives, rejected for negatives."""
    n = len(rows)
    lat = [x["elapsed_ms"] for x in rows]
    out: dict = {"n": n, "positive": rows[0]["positive"] if rows else None}
    if rows and rows[0]["positive"]:
        found = [x for x in rows if x["found"]]
        err = [x["pos_err_m"] for x in found]
        correct = sum(e <= CORRECT_M for e in err)
        out.update(
            found=len(found),
            correct=correct,
            wrong=len(found) - correct,
            false_positives=0,
            found_rate=r(len(found) / n),
            rate=r(correct / n),
            pos_err_median_m=r(pct(err, 50), 4),
        )
    else:
        fp = sum(x["found"] for x in rows)
        out.update(false_positives=fp, wrong=0, rate=r(1 - fp / n) if n else None)
    # How they were answered: after the direct-matching fallback; the focal length used.
    diags = [x.get("diagnostics") or {} for x in rows]
    out["fallback_direct"] = sum("first_pass" in d for d in diags)
    out["guided"] = sum(bool(d.get("guided")) for d in diags)  # placed by the guided pass
    out["focal_source"] = dict(Counter(d["focal_source"] for d in diags if "focal_source" in d))
    out["latency_ms"] = {"p50": r(pct(lat, 50), 1), "p95": r(pct(lat, 95), 1)}
    return out


def by_variant(rows: list[dict]) -> dict[str, dict]:
    order = list(dict.fromkeys(x["variant"] for x in rows))
    return {v: variant_stats([x for x in rows if x["variant"] == v]) for v in order}


def flagged(rows: list[dict]) -> list[dict]:
    """False positives and wrong answers: what the answer said about them."""
    out = []
    for x in rows:
        wrong = x["positive"] and x["found"] and x["pos_err_m"] > CORRECT_M
        if x["found"] and (wrong or not x["positive"]):
            out.append(
                {
                    "seed": x.get("seed"),
                    "name": x["name"],
                    "variant": x["variant"],
                    "kind": "wrong answer" if wrong else "false positive",
                    "pos_err_m": r(x.get("pos_err_m"), 3),
                    "inliers": x["inliers"],
                    "diagnostics": x.get("diagnostics"),
                }
            )
    return out


def print_seed_table(title: str, variants: dict[str, dict]) -> None:
    print(f"\n== {title}")
    print("  variant       found  <=0.5m  wrong   FP   med err m   p50 ms   p95 ms")
    for v, c in variants.items():
        lat = c["latency_ms"]
        if c["positive"]:
            cols = (
                f"{c['found']:3d}/{c['n']:<3d} {c['correct']:3d}/{c['n']:<3d} {c['wrong']:4d}    -"
                f"   {c['pos_err_median_m'] if c['pos_err_median_m'] is not None else '-':>9}"
            )
        else:
            cols = f"      -       -     - {c['false_positives']:2d}/{c['n']:<2d}        -"
        print(f"  {v:12s} {cols} {lat['p50']:8} {lat['p95']:8}")


def seeds_main(args) -> int:
    """`--seeds`: the localisation over many varied rooms, each on its own map."""
    import navigation_scenes as scenes  # bench/, on sys.path as this script's folder

    config = LocalizerConfig()
    if args.without_guided:
        config = replace(config, guided=replace(config.guided, enabled=False))
    spec = synth_spec(args)
    load0 = [round(v, 2) for v in os.getloadavg()]
    t_all = time.perf_counter()
    per_seed: dict[str, dict] = {}
    skipped = []
    pooled_rows: list[dict] = []
    for seed in scenes.parse_seeds(args.seeds):
        scene, bundle = scenes.scene_dir(seed), scenes.map_dir(seed)
        summary = bundle.parent / "map_summary.json"  # written last: the map is complete
        if not summary.is_file() or not (scene / "ground_truth" / "queries.json").is_file():
            why = (
                "no map_summary.json (map not complete)" if not summary.is_file() else "no queries"
            )
            print(f"skipping {scene.name}: {why}", flush=True)
            skipped.append({"seed": seed, "why": why})
            continue
        t0 = time.perf_counter()
        queries = load_queries(scene)
        queries += synthesized(queries, spec)
        with Localizer(bundle, scene.name, config) as loc:
            load_s = time.perf_counter() - t0
            rec = Recorder(loc)
            res = evaluate(rec, queries)
        rows = res["rows"]
        for x in rows:
            x["seed"] = seed
            diag = rec.answers[x["name"]].get("diagnostics", {})
            x["diagnostics"] = {k: v for k, v in diag.items() if k != "image"}
        wall = time.perf_counter() - t0
        pooled_rows += rows
        variants = by_variant(rows)
        per_seed[scene.name] = {
            "seed": seed,
            "bundle": str(bundle.relative_to(ROOT)),
            "map_summary": json.loads(summary.read_text()),
            "queries": len(rows),
            "load_s": r(load_s, 2),
            "wall_s": r(wall, 1),
            "latency_ms": res["latency_ms"],
            "variants": variants,
            "flagged": flagged(rows),
            "rows": rows,
        }
        print_seed_table(
            f"{scene.name}: {len(rows)} queries in {wall:.0f} s "
            f"(map {per_seed[scene.name]['map_summary'].get('registered')} photos)",
            variants,
        )
        for x in rows:
            if x["positive"] and not x["found"]:
                print(f"  missed {x['name']}: {x['reason']}")
        for f in per_seed[scene.name]["flagged"]:
            print(
                f"  {f['kind'].upper()} {f['name']}: {f['inliers']} inliers, "
                f"error {f['pos_err_m']} m, {f['diagnostics']}"
            )
        sys.stdout.flush()
    if not per_seed:
        print("no complete seed: nothing measured", file=sys.stderr)
        return 1

    overall: dict = {}
    for v, c in by_variant(pooled_rows).items():
        rates = {
            name: s["variants"][v]["rate"] for name, s in per_seed.items() if v in s["variants"]
        }
        low = min(rates.values())
        worst = [k for k, x in rates.items() if x == low]
        overall[v] = {
            **c,
            "mean_rate": r(statistics.mean(rates.values())),
            "worst_rate": low,
            # every seed at the lowest rate; "all" in the table when they tie
            "worst_seeds": worst,
        }
    lat = [x["elapsed_ms"] for x in pooled_rows]
    flags = flagged(pooled_rows)
    result = {
        "machine": {
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_at_start": load0,
            "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
        },
        "note": "measured on a 2-core machine shared with other work (rendering and mapping)",
        "config": config_record(config),
        "correct_within_m": CORRECT_M,
        "rate": "positives: found within correct_within_m / all; negatives: rejected / all",
        "noexif_from": spec.get("noexif"),
        "synthesized": {v: {"from": b, "how": SYNTH[v][2]} for v, b in spec.items()},
        "seeds_requested": args.seeds,
        "seeds": [s["seed"] for s in per_seed.values()],
        "skipped": skipped,
        "wall_s": r(time.perf_counter() - t_all, 1),
        "overall": {
            "variants": overall,
            "false_positives": sum(c["false_positives"] for c in overall.values()),
            "wrong_answers": sum(c["wrong"] for c in overall.values()),
            "latency_ms": {"p50": r(pct(lat, 50), 1), "p95": r(pct(lat, 95), 1)},
            "flagged": flags,
        },
        "per_seed": per_seed,
    }

    names = ", ".join(per_seed)
    print(f"\n== over {len(per_seed)} seed(s) ({names}); rate: within {CORRECT_M} m / rejected")
    print("   (fallback: answered after matching every 3D point, the candidates gave no pose;")
    print("    guided: placed by the guided second look, docs/localization.md)")
    print(
        "  variant        n  pooled   mean  worst (seed)        found  wrong  FP  med err m   p95 ms"
        "  fallback  guided"
    )
    for v, c in overall.items():
        found = f"{c['found']:3d}/{c['n']:<3d}" if c["positive"] else "      -"
        err = c.get("pos_err_median_m")
        ws = "all" if len(c["worst_seeds"]) == len(per_seed) > 1 else ",".join(c["worst_seeds"])
        print(
            f"  {v:12s} {c['n']:3d}  {c['rate']:6.3f} {c['mean_rate']:6.3f} "
            f"{c['worst_rate']:6.3f} ({ws:9s})  {found} {c['wrong']:5d} "
            f"{c['false_positives']:3d} {err if err is not None else '-':>10} {c['latency_ms']['p95']:8}"
            f"  {c['fallback_direct']:8d}  {c['guided']:6d}"
        )
    o = result["overall"]
    print(
        f"false positives {o['false_positives']}, wrong answers {o['wrong_answers']}; "
        f"latency ms p50 {o['latency_ms']['p50']} p95 {o['latency_ms']['p95']}; "
        f"{result['wall_s']} s; load average {load0} -> {result['machine']['load_average_at_end']} "
        f"on {os.cpu_count()} cores"
    )
    for f in flags:
        print(f"  {f['kind']} {f['seed']}/{f['name']}: {f['inliers']} inliers, {f['pos_err_m']} m")
    if skipped:
        notes = [f"varied-{s['seed']} ({s['why']})" for s in skipped]
        print(f"skipped: {', '.join(notes)}")

    write_result(result, Path(args.out or ROOT / "bench/results/localization_seeds.json"))
    return 0


# --datasets: leave-one-out on the real photo sets --------------------------------------

DATASETS = ROOT.parent / "shared" / "datasets"
TUM_PINHOLE = (535.4, 539.2, 320.1, 247.6)  # fr3's published intrinsics (datasets README)
SCENE_SIZE = (
    "diagonal of the box from the 5th to the 95th percentile, per axis, of the full map's "
    "3D points in the reference frame"
)
SCENE_SIZE_WHY = (
    "it measures the photographed space itself (what one would call the size of the room), "
    "not how far the camera walked, and the percentiles drop stray far points"
)


@dataclass
class RealSet:
    name: str
    photos: Path  # the set's photos under their map names (links), nothing else
    options: BuildOptions
    camera: str  # how the intrinsics were given
    # true camera centres and cam_from_world rotations; None: the full map is the reference
    centres: dict[str, np.ndarray] | None = None
    rotations: dict[str, np.ndarray] | None = None
    truth: str = ""


def link_photos(paths: list[tuple[str, Path]], d: Path) -> Path:
    """A folder of links named `name` -> photo `path`, made afresh."""
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir(parents=True)
    for name, p in paths:
        os.symlink(p.resolve(), d / name)
    return d


def strecha_camera(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(cam_from_world rotation, centre) of a Strecha .camera file: K (3 rows), radial
    distortion (1), R camera-to-world (3), C the centre in metres (1), width height (1)."""
    rows = [[float(v) for v in ln.split()] for ln in path.read_text().splitlines() if ln.strip()]
    if len(rows) != 9 or any(len(x) != 3 for x in rows[:8]):
        raise ValueError(f"{path}: not a Strecha camera file (K, distortion, R, C, size)")
    cam_to_world = np.array(rows[4:7])
    if not np.allclose(cam_to_world @ cam_to_world.T, np.eye(3), atol=1e-4):
        raise ValueError(f"{path}: R is not a rotation")
    return cam_to_world.T, np.array(rows[7])


def real_sets(work: Path, only: set[str] | None) -> tuple[list[RealSet], list[dict]]:
    """The sets of DATASETS that are present (and in `only`), and the skipped ones."""
    from bench_mapping import gallery_photos  # bench/, on sys.path as this script's folder

    from pipeline.localization.kapture import Y_UP, mapping_views

    sets, skipped = [], []

    def absent(name: str, folder: Path) -> bool:
        if only is not None and name not in only:
            return True
        if not folder.is_dir():
            print(f"skipping {name}: {folder} absent", flush=True)
            skipped.append({"set": name, "why": f"{folder} absent"})
            return True
        return False

    tum = DATASETS / "tum-fr3-office" / "rgb"
    if not absent("tum-fr3-office", tum):
        photos = [(p.name, p) for p in sorted(tum.iterdir()) if p.suffix == ".png"]
        sets.append(
            RealSet(
                "tum-fr3-office",
                link_photos(photos, work / "tum-fr3-office" / "photos"),
                replace(BuildOptions(), camera=CameraSpec("PINHOLE", TUM_PINHOLE)),
                f"PINHOLE {TUM_PINHOLE} (published)",
            )
        )
    gal = DATASETS / "virtual-gallery"
    if not absent("virtual-gallery", gal):
        d, centres = gallery_photos(work)  # the mapping benchmark's names and true centres
        rotations = {}
        for v in mapping_views(gal):  # the same poses, turned to +Y up: turn them back
            name = v.name.replace("/", "_")
            if not np.allclose(Y_UP @ v.pose.center, centres[name], atol=1e-6):
                raise SystemExit(f"virtual-gallery: {name}: the two readings of the truth differ")
            rotations[name] = v.pose.R @ Y_UP
        sets.append(
            RealSet(
                "virtual-gallery",
                d,
                BuildOptions(),
                "none (rendered JPEG, no EXIF: estimated)",
                centres,
                rotations,
                "kapture mapping trajectories and rigs (metres, the set's own frame, +Y down)",
            )
        )
    fountain = DATASETS / "strecha-fountain-p11"
    if not absent("strecha-fountain-p11", fountain):
        photos = [(p.name, p) for p in sorted((fountain / "images").glob("*.jpg"))]
        cams = {n: strecha_camera(fountain / "gt_dense_cameras" / f"{n}.camera") for n, _ in photos}
        sets.append(
            RealSet(
                "strecha-fountain-p11",
                link_photos(photos, work / "strecha-fountain-p11" / "photos"),
                BuildOptions(),
                "none (no EXIF: estimated)",
                {n: c for n, (_, c) in cams.items()},
                {n: R for n, (R, _) in cams.items()},
                "gt_dense_cameras (measured, metres)",
            )
        )
    return sets, skipped


def map_poses(bundle: str | os.PathLike):
    """(reconstruction, centres, cam_from_world rotations) of a bundle's map."""
    rec = mapbundle.load(bundle).reconstruction()
    rots = {
        rec.image(i).name: np.asarray(rec.image(i).cam_from_world().rotation.matrix())
        for i in rec.reg_image_ids()
    }
    return rec, camera_centres(rec), rots


def rotation_alignment(
    rots: dict[str, np.ndarray], ref: dict[str, np.ndarray], names: list[str]
) -> np.ndarray:
    """M with ref[n] ~ rots[n] @ M over `names` (cam_from_world rotations): the rotation
    nearest the mean of rots[n]^T ref[n]. Centres nearly on one line or plane (a rig driven
    straight) fix the tilt about that line poorly; the cameras' rotations fix it well."""
    U, _, Vt = np.linalg.svd(sum(rots[n].T @ ref[n] for n in names))
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def scene_size(points: np.ndarray) -> float:
    lo, hi = np.percentile(points, [5, 95], axis=0)
    return float(np.linalg.norm(hi - lo))


def max_spread(centres: list[np.ndarray]) -> float:
    c = np.asarray(centres)
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=2))) if len(c) > 1 else 0.0


def leave_one_out(
    rs: RealSet,
    name: str,
    ref_c: dict[str, np.ndarray],
    ref_r: dict[str, np.ndarray],
    size: float,
    work: Path,
    config: LocalizerConfig,
) -> dict:
    """Map the set without `name`, localise `name` against it, and put the answer in the
    reference frame by the similarity fitted on the camera centres both maps share."""
    others = [(p.name, p) for p in sorted(rs.photos.iterdir()) if p.name != name]
    d = link_photos(others, work / rs.name / "loo-photos")
    out = work / rs.name / "loo-map"
    shutil.rmtree(out, ignore_errors=True)
    row: dict = {"name": name, "found": False}
    t0 = time.perf_counter()
    try:
        s = build_map(d, out, options=rs.options)
    except ValueError as exc:  # BuildError, GCPError
        row["reason"] = f"no map of the other photos: {exc}"
        return row
    row["map"] = {
        "photos": s.photos_given,
        "registered": s.photos_registered,
        "fragments": s.fragments,
        "build_s": r(time.perf_counter() - t0, 1),
    }
    _, centres, rots = map_poses(out)
    shared = [n for n in sorted(centres) if n in ref_c]
    T = M = None
    if len(shared) >= 3:
        src = np.array([centres[n] for n in shared])
        dst = np.array([ref_c[n] for n in shared])
        T = umeyama(src, dst)
        res = np.linalg.norm(T.apply(src) - dst, axis=1)
        M = rotation_alignment(rots, ref_r, [n for n in shared if n in ref_r])
        row["alignment"] = {
            "cameras": len(shared),
            "residual_median": r(np.median(res), 5),
            "residual_max": r(res.max(), 5),
            "rotation_vs_centres_deg": r(rotation_error_deg(T.R.T, M)),
        }
    with Localizer(out, f"loo-{name}", config) as loc:
        if shared:  # warm the workers with a photo of the map (untimed): a frame check too
            w = shared[0]
            a = loc.localize((rs.photos / w).read_bytes(), w)
            if a["found"] and T is not None:
                c = T.apply(Pose.from_json(a["cam_from_world"]).center)
                row["warmup"] = {"name": w, "error": r(np.linalg.norm(c - ref_c[w]), 5)}
        try:
            a = loc.localize((rs.photos / name).read_bytes(), name)
        except ValueError as exc:  # BadImage
            row["reason"] = f"not a readable photo: {exc}"
            return row
    diag = a.get("diagnostics") or {}
    row.update(
        found=a["found"],
        reason=a.get("reason"),
        inliers=a.get("inliers"),
        elapsed_ms=a["elapsed_ms"],
        focal_source=diag.get("focal_source"),
        focal_px=diag.get("focal_px"),
    )
    if not a["found"]:
        return row
    if T is None:
        row["no_error"] = f"only {len(shared)} cameras shared with the reference: no alignment"
        return row
    est = Pose.from_json(a["cam_from_world"])
    err = float(np.linalg.norm(T.apply(est.center) - ref_c[name]))
    # the rotation through the shared cameras' rotations (M), not the similarity's R
    row.update(
        pos_err=r(err, 5),
        rel_err=r(err / size, 6),
        rot_err_deg=r(rotation_error_deg(est.R @ M, ref_r[name])),
    )
    return row


def real_set(rs: RealSet, work: Path, config: LocalizerConfig) -> dict:
    """Registration of the full map, then leave-one-out over its registered photos."""
    full = work / rs.name / "full-map"
    shutil.rmtree(full, ignore_errors=True)
    names = sorted(p.name for p in rs.photos.iterdir())
    t0 = time.perf_counter()
    s = build_map(rs.photos, full, options=rs.options)
    out: dict = {
        "photos": s.photos_given,
        "registered": s.photos_registered,
        "registered_ratio": r(s.registered_ratio),
        "fragments": s.fragments,
        "points": s.points,
        "metric": s.metric,
        "build_s": r(time.perf_counter() - t0, 1),
        "failures": s.failures,
        "camera": rs.camera,
    }
    rec, centres, rots = map_poses(full)
    out["unregistered"] = [n for n in names if n not in centres]
    points = np.array([p.xyz for p in rec.points3D.values()])
    if rs.centres is None:
        ref_c, ref_r = centres, rots
        out["reference"] = "the full map (no ground truth): its camera centres and rotations"
        out["unit"] = "m" if s.metric else "map unit"  # not metric: scaled by a camera height
    else:
        ref_c, ref_r = rs.centres, rs.rotations or {}
        out["reference"] = f"ground truth: {rs.truth}"
        out["unit"] = "m"
        shared = [n for n in sorted(centres) if n in ref_c]
        T = umeyama([centres[n] for n in shared], [ref_c[n] for n in shared])
        src = np.array([centres[n] for n in shared])
        e = np.linalg.norm(T.apply(src) - [ref_c[n] for n in shared], axis=1)
        M = rotation_alignment(rots, ref_r, shared)
        re = [rotation_error_deg(rots[n] @ M, ref_r[n]) for n in shared]
        out["full_map_error"] = {
            "n": len(e),
            "centre_median": r(np.median(e), 5),
            "centre_max": r(e.max(), 5),
            "rot_median_deg": r(np.median(re)),
            "rot_max_deg": r(max(re)),
        }
        points = T.apply(points)
    size = scene_size(points)
    out["scene_size"] = r(size, 4)
    out["camera_spread"] = r(max_spread([ref_c[n] for n in names if n in ref_c]), 4)
    print(
        f"{rs.name}: {s.photos_registered}/{s.photos_given} registered, {s.fragments} "
        f"fragment(s), scene size {size:.3f} {out['unit']}",
        flush=True,
    )
    rows = []
    for name in [n for n in names if n in centres]:
        row = leave_one_out(rs, name, ref_c, ref_r, size, work, config)
        rows.append(row)
        print(
            f"  {name}: found {row['found']} {row.get('reason') or ''}"
            f" err {row.get('pos_err')} ({row.get('rel_err')} of the scene)"
            f" {row.get('rot_err_deg')} deg {row.get('elapsed_ms')} ms {row.get('no_error') or ''}",
            flush=True,
        )
    err = [x["pos_err"] for x in rows if "pos_err" in x]
    rel = [x["rel_err"] for x in rows if "rel_err" in x]
    rot = [x["rot_err_deg"] for x in rows if "rot_err_deg" in x]
    lat = [x["elapsed_ms"] for x in rows if "elapsed_ms" in x]
    out["loo"] = {
        "total": len(rows),
        "found": sum(x["found"] for x in rows),
        "with_error": len(err),
        "pos_err": {"median": r(pct(err, 50), 5), "max": r(max(err, default=None), 5)},
        "rel_err": {"median": r(pct(rel, 50), 6), "max": r(max(rel, default=None), 6)},
        "rot_err_deg": {"median": r(pct(rot, 50)), "max": r(max(rot, default=None))},
        "latency_ms": {"p50": r(pct(lat, 50), 1), "max": r(max(lat, default=None), 1)},
        "wall_s": r(time.perf_counter() - t0, 1),
    }
    out["rows"] = rows
    return out


def print_datasets_table(per_set: dict[str, dict]) -> None:
    print("\n== real photo sets: registration, leave-one-out localisation")
    print(
        "  set                   reg  frag   LOO    med err   max err  unit           "
        "med rel   max rel  med rot  p50 ms  scene"
    )

    def f(v, spec):
        return "-" if v is None else format(v, spec)

    for name, x in per_set.items():
        lo = x["loo"]
        print(
            f"  {name:20s} {x['registered']:2d}/{x['photos']:<2d} {x['fragments']:4d} "
            f"{lo['found']:2d}/{lo['total']:<2d} {f(lo['pos_err']['median'], '9.4f')} "
            f"{f(lo['pos_err']['max'], '9.4f')}  {x['unit']:13s} "
            f"{f(lo['rel_err']['median'], '8.5f')}  {f(lo['rel_err']['max'], '8.5f')} "
            f"{f(lo['rot_err_deg']['median'], '8.2f')} {f(lo['latency_ms']['p50'], '7.0f')} "
            f"{x['scene_size']:6.2f}"
        )


def datasets_main(args) -> int:
    """`--datasets`: registration and leave-one-out localisation on the real photo sets."""
    config = LocalizerConfig()
    load0 = [round(v, 2) for v in os.getloadavg()]
    t_all = time.perf_counter()
    only = {s.strip() for s in args.sets.split(",") if s.strip()} if args.sets else None
    work = Path(tempfile.mkdtemp(prefix="bench-loc-datasets-"))
    info = parallel.init()
    try:
        sets, skipped = real_sets(work, only)
        per_set = {rs.name: real_set(rs, work, config) for rs in sets}
    finally:
        if info.started_here:
            parallel.shutdown()
        shutil.rmtree(work, ignore_errors=True)
    if not per_set:
        print("no real photo set present: nothing measured", file=sys.stderr)
        return 1
    result = {
        "machine": {
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_at_start": load0,
            "load_average_at_end": [round(v, 2) for v in os.getloadavg()],
        },
        "note": "measured on a 2-core machine shared with other work",
        "datasets": str(DATASETS),
        "config": config_record(config),
        "method": (
            "full map of all photos (pipeline.mapping.build_map, default options); then for "
            "each registered photo a map of all the others, a Localizer on it (warmed with "
            "one of its own photos, untimed), the left-out photo's bytes localised; a found "
            "camera centre is put in the reference frame by the similarity (umeyama) fitted "
            "on the camera centres the leave-one-out map and the reference share, and its "
            "error is the distance to the reference centre; the rotation error is taken after "
            "the rotation fitted on the shared cameras' rotations (the centres of a rig "
            "driven straight fix the tilt about its line poorly: 1.8 deg on virtual-gallery)"
        ),
        "scene_size": SCENE_SIZE,
        "scene_size_why": SCENE_SIZE_WHY,
        "rel_err": "position error / scene_size",
        "camera_spread": "largest distance between two reference camera centres (context)",
        "skipped": skipped,
        "wall_s": r(time.perf_counter() - t_all, 1),
        "sets": per_set,
    }
    print_datasets_table(per_set)
    m = result["machine"]
    print(
        f"{result['wall_s']} s; load average {m['load_average_at_start']} -> "
        f"{m['load_average_at_end']} on {os.cpu_count()} cores"
    )
    for name, x in per_set.items():
        for row in x["rows"]:
            if not row["found"]:
                print(f"  {name}/{row['name']} not found: {row.get('reason')}")
            elif "no_error" in row:
                print(f"  {name}/{row['name']}: {row['no_error']}")
    write_result(result, Path(args.out or ROOT / "bench/results/localization_datasets.json"))
    return 0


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
    ap.add_argument(
        "--seeds",
        default=None,
        help="e.g. 1-10: the varied rooms with a complete map instead of --scene",
    )
    ap.add_argument(
        "--noexif-from",
        default="mapping",
        help="with --seeds: the variant whose positives are also run without EXIF ('' none)",
    )
    ap.add_argument(
        "--without-guided",
        action="store_true",
        help="with --seeds: the guided second look switched off (to compare)",
    )
    ap.add_argument(
        "--synth",
        default="all",
        help="with --seeds: synthesized variants, a comma list of "
        f"{','.join(SYNTH)} ('all', the default; '' none)",
    )
    ap.add_argument(
        "--datasets",
        action="store_true",
        help="registration and leave-one-out localisation on the real photo sets in "
        f"{DATASETS} instead of --scene",
    )
    ap.add_argument(
        "--sets",
        default=None,
        help="with --datasets: a comma list of the sets to run (default all present)",
    )
    ap.add_argument(
        "--out",
        default=None,
        help="default bench/results/localization.json (--seeds: localization_seeds.json, "
        "--datasets: localization_datasets.json)",
    )
    args = ap.parse_args()
    if args.datasets:
        return datasets_main(args)
    if args.seeds:
        return seeds_main(args)
    args.out = args.out or str(ROOT / "bench/results/localization.json")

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
    write_result(result, Path(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
