"""Mapping benchmark: registered ratio, fragments, GCP-aligned camera-centre error, wall
time per stage, scaling, pair selection, grow against rebuild, bad photos, real sets.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_mapping.py \
        [--scene data/scenes/full-1] [--parts features,scaling,speed,large,pairs,grow,sparse,merge,fragments,robust,datasets]

Parts (each adds its section to bench/results/mapping.json, so they can run separately):
- features: feature budget / image size trade-off on the first 75 photos;
- scaling: default build of the first 75, 150, 300 photos (capture order) and of all;
- pairs: on the first 150 photos, windowed only / windowed + retrieval / exhaustive;
- mapper: the global mapper on the first 150 photos (compare with pairs' default row);
- speed: the first 300 photos side by side in one run (`--speed-photos`, `SPEED_ROWS`):
  the defaults before (window 15, COLMAP's global bundle adjustment); the same with the
  matcher before it skipped pairs with too few matches for their inliers; a window of 8
  with retrieval covering the loops; the global mapper; 1024 SIFT features; a lighter
  global bundle adjustment; window 8 with the lighter one (the defaults now); the same with
  each global bundle adjustment repeated at most twice (COLMAP: five times); each row
  with the load average at its start and its bundle's size;
- large: build time by stage at 150, 300 and 600 photos of the large hall (`--size large`,
  rendered into data/scenes/large-1 when missing), each size's cost per photo against
  the first's (1.0: linear);
- seeds (not in the default parts): the defaults on the navigation benchmark's varied rooms
  (`--seeds 11-17`, rendered by bench/navigation_scenes.py; they were chosen on full-1),
  every photo, beside the maps built there with the defaults before; the worst seed;
- grow: build the first half of the photos, grow with the second half, beside the full
  build's time;
- sparse: every second photo of the first 120 built alone (a thin, uneven upload: its
  fragments as the build reports them), then grown with the 60 photos in between;
- merge: two maps built apart from the two halves of the walk, which share the middle
  fifth (each takes every other photo of it), merged (pipeline/mapping/merge_maps.py);
- refreshes: the small scene's map refreshed three times over the same changed area
  (`--changed 2`, three visits with photos from other places): photos, points and bundle
  sizes after each (the live part: what a server fetches, without database.db and
  retrieval.npz, which only grow reads); always on data/scenes/small-1;
- fragments: the scene made to fragment (two rooms and a bare corridor, `scene generate
  --size tworooms`, rendered into data/scenes/tworooms-1 when missing): every photo,
  the photos without the corridor's (no photo links the rooms), and that map grown with
  the corridor's photos; fragments before and after merging and the GCP join;
- robust: the first 150 photos + a truncated JPEG + a photo of another place;
- datasets: tum-fr3-office (its published intrinsics) and virtual-gallery (12 mapping
  photos; camera centres against its ground truth after a similarity alignment).
Subsets take the first N photos of the scene in capture order, with the scene's GCPs that
fall inside them when there are at least 4, else 6 photos spread evenly over the subset with
their true camera centres as GCPs (the scene has one GCP every ~50 photos).
Every figure is one run on a 2-core machine that other work shared at the time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import mapbundle, parallel  # noqa: E402
from pipeline.mapping import BuildOptions, build_map, grow_map  # noqa: E402
from pipeline.mapping.database import CameraSpec  # noqa: E402
from pipeline.mapping.georef import camera_centres, umeyama  # noqa: E402
from pipeline.mapping.mapper import MapperKind  # noqa: E402
from pipeline.mapping.pairs import PairMode  # noqa: E402

DATASETS = ROOT.parent / "shared" / "datasets"
RESULTS = ROOT / "bench" / "results" / "mapping.json"


def r(v, nd=4):
    return None if v is None else round(float(v), nd)


def truth_of(scene: Path) -> dict[str, np.ndarray]:
    rows = json.loads((scene / "ground_truth" / "images.json").read_text())
    return {d["name"]: np.array(d["position"]) for d in rows}


def subset(scene: Path, n: int | None, work: Path, extra: dict[str, Path] | None = None):
    """A photo dir with the first n photos (links) and a GCP file restricted to them."""
    photos = sorted((scene / "images").iterdir())[:n]
    d = work / f"photos-{n or 'all'}-{len(extra or {})}"
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    for p in photos:
        os.symlink(p.resolve(), d / p.name)
    for name, src in (extra or {}).items():
        os.symlink(src.resolve(), d / name) if src.exists() else None
    names = {p.name for p in photos}
    lines = (scene / "ground_truth" / "gcp.csv").read_text().splitlines()
    keep = [lines[0]] + [ln for ln in lines[1:] if ln.split(",")[0] in names]
    if len(keep) < 5:
        # fewer than 4 of the scene's GCPs fall inside a short prefix: take 6 photos
        # spread over it with their true camera centres (which is what a GCP measures)
        truth = truth_of(scene)
        pick = [photos[int(k)].name for k in np.linspace(0, len(photos) - 1, 6)]
        keep = [lines[0]] + [
            f"{m},{truth[m][0]:.4f},{truth[m][1]:.4f},{truth[m][2]:.4f}" for m in pick
        ]
    gcp = work / f"gcp-{n or 'all'}.csv"
    gcp.write_text("\n".join(keep) + "\n")
    return d, gcp, len(photos)


def centre_errors(bundle_dir: str, truth: dict[str, np.ndarray], align: bool = False) -> dict:
    c = camera_centres(mapbundle.load(bundle_dir).reconstruction())
    names = [n for n in c if n in truth]
    if not names:
        return {}
    src = np.array([c[n] for n in names])
    dst = np.array([truth[n] for n in names])
    if align:
        src = umeyama(src, dst).apply(src)
    e = np.linalg.norm(src - dst, axis=1)
    return {
        "median_m": r(np.median(e)),
        "p95_m": r(np.percentile(e, 95)),
        "max_m": r(e.max()),
        "n": len(e),
    }


def run(photos, out: Path, gcp=None, options=None, truth=None, align=False, label="") -> dict:
    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    s = build_map(photos, out, gcp=gcp, options=options or BuildOptions())
    wall = time.perf_counter() - t0
    row = {
        "label": label,
        "photos": s.photos_given,
        "registered": s.photos_registered,
        "registered_ratio": r(s.registered_ratio),
        "fragments": s.fragments,
        "pairs_matched": s.pairs_matched,
        "pairs_verified": s.pairs_verified,
        "points": s.points,
        "reproj_px": s.mean_reprojection_error_px,
        "metric": s.metric,
        "timings_s": s.timings_s,
        "cpu_s": s.cpu_s,
        "wall_s": r(wall, 1),
        "failures": s.failures,
    }
    if truth:
        row["centre_error"] = centre_errors(s.bundle_dir, truth, align=align)
    row["sizes"] = sz = _sizes(Path(s.bundle_dir))
    n = max(1, s.photos_given)
    sz["live_mb_per_500_photos"] = r(sz["live_mb"] * 500 / n, 1)
    sz["bundle_mb_per_500_photos"] = r(sz["bundle_mb"] * 500 / n, 1)
    print(
        f"  {label:<28} {row['registered']}/{row['photos']} reg, {row['fragments']} frag, "
        f"{row['pairs_matched']} pairs, {row['wall_s']} s, err {row.get('centre_error')}",
        file=sys.stderr,
    )
    return row


def grown_row(s, label: str, wall: float, truth, **extra) -> dict:
    """The row of a grow (or a merge, which is one) from its BuildSummary, printed too."""
    row = {
        "label": label,
        "photos": s.photos_given,
        "registered": s.photos_registered,
        "registered_ratio": r(s.registered_ratio),
        "registered_new": s.registered_new,
        "fragments": s.fragments,
        "pairs_matched": s.pairs_matched,
        "metric": s.metric,
        "timings_s": s.timings_s,
        "cpu_s": s.cpu_s,
        "wall_s": r(wall, 1),
        "centre_error": centre_errors(s.bundle_dir, truth),
        **extra,
    }
    print(f"  {label:<28} {row['registered']}/{row['photos']} reg, {row['fragments']} frag, "
          f"err {row['centre_error']}", file=sys.stderr)  # fmt: skip
    return row


def table(rows: list[dict], cols: list[tuple[str, str]]) -> str:
    def get(row, key):
        v = row
        for k in key.split("."):
            v = v.get(k) if isinstance(v, dict) else None
        return "" if v is None else str(v)

    widths = [max(len(h), *(len(get(x, k)) for x in rows)) for h, k in cols]
    lines = ["  ".join(h.ljust(w) for (h, _), w in zip(cols, widths, strict=True))]
    for x in rows:
        lines.append("  ".join(get(x, k).ljust(w) for (_, k), w in zip(cols, widths, strict=True)))
    return "\n".join(lines)


MAIN_COLS = [
    ("run", "label"),
    ("photos", "photos"),
    ("reg", "registered"),
    ("ratio", "registered_ratio"),
    ("frag", "fragments"),
    ("pairs", "pairs_matched"),
    ("feat s", "timings_s.features"),
    ("match s", "timings_s.matching"),
    ("map s", "timings_s.mapping"),
    ("merge s", "timings_s.merging"),
    ("total s", "timings_s.total"),
    ("cpu s", "cpu_s.total"),
    ("err med m", "centre_error.median_m"),
    ("err p95 m", "centre_error.p95_m"),
]


SPEED_COLS = [
    *MAIN_COLS[:5],
    ("verified", "pairs_verified"),
    *MAIN_COLS[5:],
    ("live MB/500", "sizes.live_mb_per_500_photos"),
    ("load", "load_average_start"),
]


def part_features(scene, work, truth):
    rows = []
    for side, feats in [(800, 1024), (1024, 2048), (1024, 4096), (1600, 4096)]:
        d, gcp, _ = subset(scene, 75, work)
        o = replace(
            BuildOptions(localization_index=False),
            features=replace(BuildOptions().features, max_long_side=side, max_num_features=feats),
        )
        rows.append(run(d, work / "b", gcp, o, truth, label=f"side {side}, {feats} features"))
    return rows


def part_scaling(scene, work, truth, sizes, keep: Path | None = None):
    """`keep`: where to copy the bundle of the build of all photos (for the navigation and
    localisation benchmarks), instead of building it a second time."""
    rows = []
    for n in sizes:
        d, gcp, k = subset(scene, n or None, work)
        rows.append(run(d, work / "b", gcp, BuildOptions(), truth, label=f"first {k}"))
        if keep is not None and not n:
            shutil.rmtree(keep, ignore_errors=True)
            shutil.copytree(work / "b", keep)
            print(f"  kept the bundle of all photos in {keep}", file=sys.stderr)
    return rows


def part_pairs(scene, work, truth, n=150, default_row=None):
    """`default_row`: the scaling part's build of the same photos with the default
    (windowed + retrieval) pairs, reused instead of built again."""
    rows = []
    for mode in (PairMode.WINDOWED, PairMode.WINDOWED_RETRIEVAL, PairMode.EXHAUSTIVE):
        if mode == PairMode.WINDOWED_RETRIEVAL and default_row is not None:
            rows.append({**default_row, "label": f"{mode.value} ({default_row['photos']})"})
            continue
        d, gcp, k = subset(scene, n, work)
        o = replace(
            BuildOptions(localization_index=False), pairs=replace(BuildOptions().pairs, mode=mode)
        )
        rows.append(run(d, work / "b", gcp, o, truth, label=f"{mode.value} ({k})"))
    return rows


def part_mapper(scene, work, truth, n=150):
    """Global mapping against the default incremental one, same pairs."""
    d, gcp, k = subset(scene, n, work)
    o = replace(
        BuildOptions(localization_index=False),
        mapper=replace(BuildOptions().mapper, kind=MapperKind.GLOBAL),
    )
    return [run(d, work / "b", gcp, o, truth, label=f"global mapper ({k})")]


# Every row says its options in full (not against the defaults, which moved to the last
# row after this table was measured): the window, the global bundle adjustment
# (COLMAP's: at every 10% of growth, every point; lighter: every 30%, without the
# redundant points) and what else differs.
COLMAP_BA = {"ba_global_ratio": 1.1, "ba_global_ignore_redundant_points": False}
W15 = {"window": 15}
SPEED_ROWS = {
    "window 15, COLMAP's BA (the default before)": {"pairs": W15, "mapper": COLMAP_BA},
    "same, every pair verified (the matcher before)": {
        "pairs": W15, "mapper": COLMAP_BA, "match": {"skip_hopeless": False},
    },
    "window 8, COLMAP's BA": {"mapper": COLMAP_BA},
    "window 15, global mapper": {"pairs": W15, "mapper": {"kind": MapperKind.GLOBAL}},
    "window 15, COLMAP's BA, 1024 SIFT features": {
        "pairs": W15, "mapper": COLMAP_BA, "features": {"max_num_features": 1024},
    },
    "window 15, lighter BA": {"pairs": W15},
    "window 8, lighter BA (the default)": {},
    "window 8, lighter BA, 2 global refinements": {"mapper": {"ba_global_max_refinements": 2}},
}  # fmt: skip


def speed_options(change: dict) -> BuildOptions:
    """BuildOptions with `change` ({stage: {field: value}}) applied to the defaults."""
    o = BuildOptions()
    return replace(o, **{k: replace(getattr(o, k), **v) for k, v in change.items()})


def part_speed(scene, work, truth, n=300, rows=None, on_row=None):
    """The same photos built with each of SPEED_ROWS (`rows`: only those labels)."""
    d, gcp, k = subset(scene, n, work)
    out = []
    for label, change in SPEED_ROWS.items():
        if rows and label not in rows:
            continue
        load = [round(v, 2) for v in os.getloadavg()]
        row = run(d, work / "b", gcp, speed_options(change), truth, label=f"{label} ({k})")
        row["load_average_start"] = load
        out.append(row)
        if on_row:
            on_row(out)
    return out


def part_grow(scene, work, truth, rebuild_row=None):
    photos = sorted((scene / "images").iterdir())
    half = len(photos) // 2
    d1, gcp1, _ = subset(scene, half, work)
    base = run(d1, work / "base", gcp1, BuildOptions(), truth, label=f"first half ({half})")
    d2 = work / "second-half"
    shutil.rmtree(d2, ignore_errors=True)
    d2.mkdir()
    for p in photos[half:]:
        os.symlink(p.resolve(), d2 / p.name)
    out = work / "grown"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    s = grow_map(work / "base", d2, out)
    wall = time.perf_counter() - t0
    grown = grown_row(s, f"grow +{len(photos) - half}", wall, truth)
    if rebuild_row is not None:  # the scaling part's build of all photos
        return {"base": base, "grow": grown, "rebuild": {**rebuild_row, "label": "rebuild (all)"}}
    full_dir, gcp_all, _ = subset(scene, None, work)
    full = run(
        full_dir, work / "full", gcp_all, BuildOptions(), truth, label=f"rebuild ({len(photos)})"
    )
    return {"base": base, "grow": grown, "rebuild": full}


def _photo_dir(work: Path, name: str, photos: list[Path]) -> Path:
    d = work / name
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    for ph in photos:
        os.symlink(ph.resolve(), d / ph.name)
    return d


def _gcp_for(scene: Path, work: Path, name: str, photos: list[Path], truth) -> Path:
    """The scene's GCPs among `photos`, or (fewer than 3) 6 of them spread evenly with
    their true camera centres."""
    rows = (scene / "ground_truth" / "gcp.csv").read_text().splitlines()
    names = {ph.name for ph in photos}
    keep = [x for x in rows[1:] if x.split(",")[0] in names]
    if len(keep) < 3:
        pick = [photos[int(k)].name for k in np.linspace(0, len(photos) - 1, 6)]
        keep = [f"{m},{truth[m][0]:.4f},{truth[m][1]:.4f},{truth[m][2]:.4f}" for m in pick]
    out = work / f"gcp-{name}.csv"
    out.write_text("\n".join([rows[0], *keep]) + "\n")
    return out


def part_sparse(scene, work, truth, n=120):
    """Every second photo of the first `n`, then the photos in between (issue 18); GCPs
    on the sparse set only (the photos in between add none)."""
    first = sorted((scene / "images").iterdir())[:n]
    dirs = {"odd": _photo_dir(work, "sparse-odd", first[::2]),
            "between": _photo_dir(work, "sparse-between", first[1::2])}  # fmt: skip
    gcp_sparse = _gcp_for(scene, work, "sparse", first[::2], truth)
    base = run(dirs["odd"], work / "sparse", gcp_sparse, BuildOptions(), truth,
               label=f"every 2nd of first {n}")  # fmt: skip
    rep = mapbundle.load(work / "sparse").report
    base["fragments_first_pass"] = rep.get("fragments_first_pass")
    base["other_fragments"] = rep.get("other_fragments")
    out = work / "sparse-grown"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    s = grow_map(work / "sparse", dirs["between"], out)
    grown = grown_row(s, f"grown +{len(first[1::2])}", time.perf_counter() - t0, truth)
    return {"sparse": base, "grown": grown}


def part_merge(scene, work, truth, share=0.2):
    """Halves built apart, sharing the middle `share` of the walk, then merged."""
    from pipeline.mapping.merge_maps import merge_maps

    photos = sorted((scene / "images").iterdir())
    n = len(photos)
    lo, hi = int(n * (1 - share) / 2), int(n * (1 + share) / 2)
    a = photos[:lo] + photos[lo:hi:2]
    b = photos[lo + 1 : hi : 2] + photos[hi:]
    rows = {}
    for name, part in (("a", a), ("b", b)):
        d = _photo_dir(work, f"merge-{name}", part)
        rows[name] = run(d, work / f"map-{name}", _gcp_for(scene, work, name, part, truth),
                         BuildOptions(), truth, label=f"half {name} ({len(part)})")  # fmt: skip
    out = work / "merged"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    s, rep = merge_maps(work / "map-a", work / "map-b", b, out)
    merged = grown_row(s, f"merged ({s.photos_given})", time.perf_counter() - t0, truth,
                       merge=rep.to_json())  # fmt: skip
    return {"overlap_photos": hi - lo, "a": rows["a"], "b": rows["b"], "merged": merged}


def part_large(work, sizes=(150, 300, 600), scene: Path | None = None, on_row=None) -> dict:
    """Build time by stage as the photo count doubles, on one building: the first 150,
    300 and 600 photos (capture order) of the large hall (`scene generate --size large`,
    rendered into data/scenes/large-1 when missing), default options."""
    from pipeline.scene.generate import generate

    scene = scene or ROOT / "data" / "scenes" / "large-1"
    generate(scene, seed=1, size="large")
    truth = truth_of(scene)
    rows = []
    for n in sizes:
        load = [round(v, 2) for v in os.getloadavg()]
        row = part_scaling(scene, work, truth, [n])[0]
        row["load_average_start"] = load
        rows.append(row)
        base = rows[0]
        for x in rows:  # cost against the first size, per photo: 1.0 is linear
            k = x["photos"] / base["photos"]
            x["wall_per_photo_vs_first"] = r(x["wall_s"] / (k * base["wall_s"]), 2)
            x["cpu_per_photo_vs_first"] = r(x["cpu_s"]["total"] / (k * base["cpu_s"]["total"]), 2)
        if on_row:
            on_row({"scene": str(scene), "rows": rows})
    return {"scene": str(scene), "rows": rows}


def part_seeds(work, seeds: list[int], on_row=None) -> dict:
    """The defaults on rooms they were not chosen on (they were chosen on full-1): the
    navigation benchmark's `varied` rooms (rendered by bench/navigation_scenes.py into
    data/scenes/varied-N; missing ones are skipped), every photo with the scene's GCPs.
    Beside each, the map that benchmark built of the same photos with the defaults before
    (data/navbench/varied-N/map: window 15, COLMAP's global bundle adjustment, an earlier
    run): its registered share and camera error compare, its time does not."""
    rows = []
    for seed in seeds:
        scene = ROOT / "data" / "scenes" / f"varied-{seed}"
        if not (scene / "ground_truth" / "gcp.csv").is_file():
            print(f"  varied-{seed}: not rendered, skipped", file=sys.stderr)
            continue
        truth = truth_of(scene)
        load = [round(v, 2) for v in os.getloadavg()]
        d, gcp, _ = subset(scene, None, work)
        row = run(d, work / "b", gcp, BuildOptions(), truth, label=f"varied-{seed}")
        row["seed"], row["load_average_start"] = seed, load
        old = ROOT / "data" / "navbench" / f"varied-{seed}" / "map"
        if (old / "stats.json").is_file():
            st = json.loads((old / "stats.json").read_text())
            row["before_defaults"] = {
                "bundle": str(old),
                "registered": st["photos_registered"],
                "registered_ratio": st["registered_ratio"],
                "fragments": st["fragments"],
                "points": st["points"],
                "centre_error": centre_errors(str(old), truth),
            }
        rows.append(row)
        if on_row:
            on_row({"rows": rows, "worst": _worst(rows)})
    return {"rows": rows, "worst": _worst(rows)}


def _worst(rows: list[dict]) -> dict:
    """The worst seed by each figure, with the defaults now and before."""
    out = {}
    for name, get in (("now", lambda x: x), ("before", lambda x: x.get("before_defaults"))):
        got = [(x["label"], get(x)) for x in rows if get(x)]
        if not got:
            continue
        out[name] = {
            "registered_ratio_min": min(g["registered_ratio"] for _, g in got),
            "fragments_max": max(g["fragments"] for _, g in got),
            "centre_median_m_max": max(g["centre_error"]["median_m"] for _, g in got),
            "centre_p95_m_max": max(g["centre_error"]["p95_m"] for _, g in got),
            "seeds": len(got),
        }
    return out


def part_fragments(work, scene: Path | None = None) -> dict:
    """The scene made to fragment (`scene generate --size tworooms`): two rooms joined by
    a bare corridor. Built from every photo; without the corridor's photos (a gap in the
    capture: no photo links the rooms); and that build grown with the corridor's photos.
    Fragments as the mapper first returned them and after fragment merging
    (pipeline/mapping/merge.py) and the GCP join (pipeline/mapping/gcp_join.py)."""
    from pipeline.scene.generate import generate

    scene = scene or ROOT / "data" / "scenes" / "tworooms-1"
    generate(scene, seed=1, size="tworooms")
    truth = truth_of(scene)
    shots = json.loads((scene / "ground_truth" / "images.json").read_text())
    photos = sorted((scene / "images").iterdir())
    corridor = {x["name"] for x in shots if x["segment"] == "corridor"}
    gap = [ph for ph in photos if ph.name not in corridor]

    def built(name: str, part: list[Path], label: str) -> dict:
        # The operator's GCP file names all six GCP photos, uploaded or not yet.
        row = run(_photo_dir(work, f"frag-{name}", part), work / f"frag-map-{name}",
                  scene / "ground_truth" / "gcp.csv", BuildOptions(), truth,
                  label=label)  # fmt: skip
        rep = mapbundle.load(work / f"frag-map-{name}").report
        row["fragments_first_pass"] = rep.get("fragments_first_pass")
        row["other_fragments"] = rep.get("other_fragments")
        return row

    rows = [built("all", photos, f"both rooms + corridor ({len(photos)})"),
            built("gap", gap, f"no corridor photos ({len(gap)})")]  # fmt: skip
    out = work / "frag-grown"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    between = _photo_dir(work, "frag-corridor", [ph for ph in photos if ph.name in corridor])
    s = grow_map(work / "frag-map-gap", between, out)
    rows.append(grown_row(s, f"gap grown +{len(corridor)} corridor", time.perf_counter() - t0,
                          truth, fragments_first_pass=None,
                          other_fragments=mapbundle.load(out).report.get("other_fragments")))  # fmt: skip
    return {"scene": str(scene), "corridor_photos": len(corridor), "rows": rows}


def _sizes(bundle: Path) -> dict:
    from contracts.mapstore import GROW_ONLY

    files = [f for f in bundle.rglob("*") if f.is_file()]
    total = sum(f.stat().st_size for f in files)
    grow_only = sum(f.stat().st_size for f in files if f.relative_to(bundle).parts[0] in GROW_ONLY)
    return {"bundle_mb": r(total / 1e6, 2), "live_mb": r((total - grow_only) / 1e6, 2),
            "grow_only_mb": r(grow_only / 1e6, 2)}  # fmt: skip


def part_refreshes(work, visits=3):
    """The small scene's map, refreshed `visits` times over one changed area."""
    from pipeline.mapping.refresh import refresh_map
    from pipeline.scene.generate import generate_changed

    small = ROOT / "data" / "scenes" / "small-1"
    truth = truth_of(small)
    base = work / "refresh-0"
    shutil.rmtree(base, ignore_errors=True)
    s = build_map(small / "images", base, gcp=small / "ground_truth" / "gcp.csv")
    rows = [{"label": "build", "photos": s.photos_given, "registered": s.photos_registered,
             "points": s.points, "retired_photos": 0, "retired_points": 0,
             "wall_s": r(s.timings_s.get("total"), 1),
             **_sizes(base)}]  # fmt: skip
    prev = base
    for v in range(visits):
        d = small / ("changed-2" if v == 0 else f"changed-2-visit{v}")
        generate_changed(d, seed=1, size="small", changed=2, visit=v)
        out = work / f"refresh-{v + 1}"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        s = refresh_map(prev, d / "images", out)
        ch = mapbundle.load(out).report.get("change") or {}
        new_truth = {**truth, **truth_of(d)}
        rows.append({
            "label": f"refresh {v + 1}", "photos": s.photos_given,
            "registered": s.photos_registered, "points": s.points,
            "retired_photos": len(ch.get("photos_retired", {})),
            "retired_points": ch.get("points_retired", 0),
            "wall_s": r(time.perf_counter() - t0, 1),
            "centre_error": centre_errors(s.bundle_dir, new_truth), **_sizes(out),
        })  # fmt: skip
        print(f"  {rows[-1]}", file=sys.stderr)
        prev = out
    return rows


def part_robust(scene, work, truth, n=150):
    first = sorted((scene / "images").iterdir())[0]
    corrupt = work / "corrupt.jpg"
    corrupt.write_bytes(first.read_bytes()[: first.stat().st_size // 3])
    extra = {"0050b.jpg": corrupt}
    tum = DATASETS / "tum-fr3-office" / "rgb"
    if tum.is_dir():
        extra["0100b.png"] = sorted(tum.iterdir())[0]
    d, gcp, k = subset(scene, n, work, extra)
    return run(d, work / "b", gcp, BuildOptions(), truth, label=f"{k} + corrupt + unrelated")


def gallery_photos(work: Path):
    sys.path.insert(0, str(ROOT / "tests"))
    from test_mapping_build import _gallery_truth  # the same parser the test uses

    photos, truth = _gallery_truth()
    d = work / "gallery"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    for name, p in photos:
        os.symlink(p.resolve(), d / name)
    return d, truth


def part_datasets(work):
    rows = []
    tum = DATASETS / "tum-fr3-office" / "rgb"
    if tum.is_dir():
        o = replace(BuildOptions(), camera=CameraSpec("PINHOLE", (535.4, 539.2, 320.1, 247.6)))
        rows.append(run(tum, work / "tum", None, o, label="tum-fr3-office"))
    if (DATASETS / "virtual-gallery").is_dir():
        d, truth = gallery_photos(work)
        rows.append(
            run(d, work / "gal", None, BuildOptions(), truth, align=True, label="virtual-gallery")
        )
    return rows


def save(results: dict, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=2))
    tmp.replace(out)


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--scene", default=str(ROOT / "data" / "scenes" / "full-1"))
    ap.add_argument(
        "--parts",
        default="features,scaling,speed,large,pairs,grow,sparse,merge,fragments,robust,datasets",
    )
    ap.add_argument("--sizes", default="75,150,300,0", help="0: all photos")
    ap.add_argument("--speed-photos", type=int, default=300)
    ap.add_argument("--large-sizes", default="150,300,600")
    ap.add_argument("--seeds", default="11-17", help="part seeds: varied rooms, e.g. 11-17")
    ap.add_argument("--speed-rows", help="';'-separated labels of the speed part's rows")
    ap.add_argument("--out", default=str(RESULTS))
    ap.add_argument("--keep-all", help="copy the bundle of the all-photos build here")
    args = ap.parse_args()
    scene = Path(args.scene)
    truth = truth_of(scene)
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    results["machine"] = {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "note": "one run per figure; the machine was shared with other work",
        "load_average_start": [round(v, 2) for v in os.getloadavg()],
    }
    results["scene"] = {"path": str(scene), "photos": len(truth)}
    work = Path(tempfile.mkdtemp(prefix="bench-mapping-"))
    parallel.init()
    try:
        for part in args.parts.split(","):
            print(f"== {part}", file=sys.stderr)
            load_before = [round(v, 2) for v in os.getloadavg()]
            if part == "features":
                results["features"] = part_features(scene, work, truth)
                print(table(results["features"], MAIN_COLS))
            elif part == "scaling":
                # one size at a time, saved as it ends; rows of other sizes from an earlier
                # run are kept
                for n in [int(x) for x in args.sizes.split(",")]:
                    keep = Path(args.keep_all) if args.keep_all else None
                    row = part_scaling(scene, work, truth, [n], keep)[0]
                    rows = [x for x in results.get("scaling", []) if x["photos"] != row["photos"]]
                    results["scaling"] = sorted(rows + [row], key=lambda x: x["photos"])
                    save(results, out)
                print(table(results["scaling"], MAIN_COLS))
            elif part == "pairs":
                same = [
                    x for x in results.get("scaling", []) if x["photos"] == min(150, len(truth))
                ]
                results["pairs"] = part_pairs(scene, work, truth, default_row=(same or [None])[0])
                print(table(results["pairs"], MAIN_COLS))
            elif part == "mapper":
                results["mapper"] = part_mapper(scene, work, truth)
                print(table(results["mapper"], MAIN_COLS))
            elif part == "speed":
                rows = args.speed_rows.split(";") if args.speed_rows else None

                def keep_rows(done, rows=rows):
                    results["speed"] = {"photos": args.speed_photos, "rows": done}
                    save(results, out)

                part_speed(scene, work, truth, args.speed_photos, rows, keep_rows)
                print(table(results["speed"]["rows"], SPEED_COLS))
            elif part == "large":
                sizes = [int(x) for x in args.large_sizes.split(",")]

                def keep_large(g):
                    results["large"] = g
                    save(results, out)

                results["large"] = g = part_large(work, sizes, on_row=keep_large)
                cols = [*SPEED_COLS[:-2], ("wall/photo vs first", "wall_per_photo_vs_first"),
                        ("cpu/photo vs first", "cpu_per_photo_vs_first"), *SPEED_COLS[-2:]]  # fmt: skip
                print(table(g["rows"], cols))
            elif part == "seeds":

                def keep_seeds(g):
                    results["seeds"] = g
                    save(results, out)

                from navigation_scenes import parse_seeds

                g = part_seeds(work, parse_seeds(args.seeds), on_row=keep_seeds)
                results["seeds"] = g
                print(table(g["rows"], SPEED_COLS))
                print(json.dumps(g["worst"], indent=1))
            elif part == "grow":
                every = [x for x in results.get("scaling", []) if x["photos"] == len(truth)]
                g = part_grow(scene, work, truth, rebuild_row=(every or [None])[0])
                results["grow"] = g
                print(table([g["base"], g["grow"], g["rebuild"]], MAIN_COLS))
            elif part == "sparse":
                results["sparse"] = part_sparse(scene, work, truth)
                print(table([results["sparse"]["sparse"], results["sparse"]["grown"]], MAIN_COLS))
            elif part == "merge":
                results["merge"] = m = part_merge(scene, work, truth)
                print(table([m["a"], m["b"], m["merged"]], MAIN_COLS))
            elif part == "refreshes":
                results["refreshes"] = rows = part_refreshes(work)
                cols = ["label", "photos", "registered", "points", "retired_photos",
                        "retired_points", "live_mb", "grow_only_mb", "wall_s"]  # fmt: skip
                print("  ".join(f"{c:>14}" for c in cols))
                for row in rows:
                    print("  ".join(f"{str(row.get(c)):>14}" for c in cols))
            elif part == "fragments":
                results["fragments"] = f = part_fragments(work)
                cols = ["label", "photos", "registered", "fragments_first_pass", "fragments",
                        "other_fragments", "metric", "wall_s"]  # fmt: skip
                print("  ".join(f"{c:>14}" for c in cols))
                for row in f["rows"]:
                    print("  ".join(f"{str(row.get(c)):>14}" for c in cols))
                    print(f"{'':>14}  camera centres: {row.get('centre_error')}")
            elif part == "robust":
                results["robust"] = part_robust(scene, work, truth)
                print(table([results["robust"]], MAIN_COLS))
                for f in results["robust"]["failures"]:
                    print(f"  failed: {f['name']}: {f['reason']}")
            elif part == "datasets":
                results["datasets"] = part_datasets(work)
                print(table(results["datasets"], MAIN_COLS))
            else:
                raise SystemExit(f"unknown part {part!r}")
            results.setdefault("load_average_by_part", {})[part] = {
                "start": load_before, "end": [round(v, 2) for v in os.getloadavg()]}  # fmt: skip
            save(results, out)
    finally:
        parallel.shutdown()
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
