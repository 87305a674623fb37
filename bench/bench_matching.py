"""Descriptor matching, side by side: the mutual check by `max` (pipeline/nearest.py)
against the column-wise argmax it replaced, on a real map's descriptors.

    RAY_AUTH_MODE=disabled .venv/bin/python bench/bench_matching.py \
        [--bundle data/maps/full-1/versions/0001] [--scene data/scenes/full-1] \
        [--pairs 300] [--queries 20] [--out bench/results/matching.json]

- Map building: pairs of the bundle's first photos (capture order, 1 to 8 apart, as the
  window pairs), each matched with both checks alternately in this process (one core, CPU
  time); the matches must be identical.
- Localisation: query photos of the scene, their SIFT as the localiser extracts it, the
  map points of their top-k retrieved photos, `top_two` with both checks (the per-worker
  step of matching a query); the answers must be identical.
- The retrieval vocabulary (pipeline/mapping/retrieval.py): its k-means against scipy's
  kmeans2 (what it replaced), on the descriptors the build samples from the same photos:
  CPU seconds and the within-cluster squared error, for three seeds.
Prints a table and writes the JSON, with the load average beside it.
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per matcher, as the workers run

from pipeline import nearest  # noqa: E402
from pipeline.localization import matching as loc_matching  # noqa: E402
from pipeline.mapping import matching as map_matching  # noqa: E402


def _cpu_ms(f) -> tuple[object, float]:
    t = time.process_time()
    out = f()
    return out, (time.process_time() - t) * 1e3


def _side_by_side(module, call, n: int) -> tuple[list[float], list[float]]:
    """CPU ms of `call(k)` for k < n with the mutual check by max and by argmax, the two
    alternating (which goes first alternates too); asserts the answers are equal."""
    by_max, by_argmax = [], []
    for k in range(n):
        order = (nearest.mutual_best, nearest.mutual_by_argmax)
        outs = {}
        for check in order if k % 2 == 0 else order[::-1]:
            module.mutual_best = check
            outs[check], ms = _cpu_ms(lambda k=k: call(k))
            (by_max if check is nearest.mutual_best else by_argmax).append(ms)
        module.mutual_best = nearest.mutual_best
        a, b = outs.values()
        same = (
            np.array_equal(a, b)
            if isinstance(a, np.ndarray)
            else all(np.array_equal(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
        )
        assert same, f"case {k}: the two checks disagree"
    return by_max, by_argmax


def _descriptors(bundle: Path) -> list[np.ndarray]:
    from pipeline.mapping.database import open_database

    db = open_database(bundle / "database.db")
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.name)
        return [np.asarray(db.read_descriptors(im.image_id).data, np.uint8) for im in images]
    finally:
        db.close()


def words_part(desc: list[np.ndarray]) -> dict:
    from scipy.cluster.vq import kmeans2

    from pipeline.mapping import retrieval

    rng = np.random.default_rng(0)
    per = max(20, min(retrieval.SAMPLE_PER_IMAGE, retrieval.MAX_SAMPLE // len(desc)))
    data = retrieval._as_float(
        np.concatenate([d[rng.choice(len(d), min(per, len(d)), replace=False)] for d in desc])
    )
    k, iters = retrieval.NUM_WORDS, retrieval.KMEANS_ITERATIONS
    sq = np.einsum("ij,ij->i", data, data)

    def error(c):
        return float(np.maximum(sq[:, None] - 2 * data @ c.T + (c * c).sum(1), 0).min(1).sum())

    rows = []
    for seed in range(3):
        ours, t_ours = _cpu_ms(
            lambda s=seed: retrieval.kmeans(data, k, iters, np.random.default_rng(s))
        )
        (theirs, _), t_theirs = _cpu_ms(
            lambda s=seed: kmeans2(data, k, iter=iters, minit="++", seed=s)
        )
        rows.append({"seed": seed, "cpu_s": round(t_ours / 1e3, 2),
                     "cpu_s_scipy": round(t_theirs / 1e3, 2), "error": round(error(ours), 1),
                     "error_scipy": round(error(theirs), 1)})  # fmt: skip
    return {"descriptors": len(data), "words": k, "iterations": iters, "rows": rows,
            "cpu_s_median": statistics.median(r["cpu_s"] for r in rows),
            "cpu_s_median_scipy": statistics.median(r["cpu_s_scipy"] for r in rows)}  # fmt: skip


def mapping_part(desc: list[np.ndarray], n_pairs: int) -> dict:
    rng = np.random.default_rng(0)
    firsts = rng.integers(0, len(desc) - 8, n_pairs)
    pairs = [(int(i), int(i + rng.integers(1, 9))) for i in firsts]
    unit = {}

    def get(i):
        if i not in unit:
            unit[i] = map_matching._unit(desc[i])
        return unit[i]

    def call(k):
        i, j = pairs[k]
        return map_matching.mutual_ratio_matches(get(i), get(j), 0.8, 0.7)

    by_max, by_argmax = _side_by_side(map_matching, call, len(pairs))
    sizes = [len(desc[i]) * len(desc[j]) for i, j in pairs]
    return _summary(by_max, by_argmax) | {
        "pairs": len(pairs),
        "photos": len(desc),
        "descriptors_per_photo_median": int(statistics.median(len(d) for d in desc)),
        "matrix_entries_median": int(statistics.median(sizes)),
    }


def localization_part(bundle: Path, scene: Path, n_queries: int) -> dict:
    from pipeline.localization.index import load_index
    from pipeline.localization.localizer import LocalizerConfig
    from pipeline.localization.query import FeatureExtractor

    cfg = LocalizerConfig()
    index = load_index(bundle)
    ext = FeatureExtractor(cfg.max_side, cfg.max_features, cfg.first_octave, cfg.peak_threshold)
    qs = [q for q in json.loads((scene / "ground_truth/queries.json").read_text())
          if q["positive"]][:n_queries]  # fmt: skip
    cases = []
    for q in qs:
        feats = ext((scene / "queries" / q["name"]).read_bytes())
        cands = loc_matching.retrieve(index, feats.descriptors, cfg.top_k)
        pts = loc_matching.candidate_points(index, [i for i, _ in cands])
        cases.append((feats.descriptors, pts))

    def call(k):
        d, pts = cases[k]
        return loc_matching.top_two(index, d, pts)

    by_max, by_argmax = _side_by_side(loc_matching, call, len(cases))
    return _summary(by_max, by_argmax) | {
        "queries": len(cases),
        "top_k": cfg.top_k,
        "candidate_points_median": int(statistics.median(len(p) for _, p in cases)),
        "query_descriptors_median": int(statistics.median(len(d) for d, _ in cases)),
    }


def _summary(by_max: list[float], by_argmax: list[float]) -> dict:
    ratio = [a / m for m, a in zip(by_max, by_argmax, strict=True) if m > 0]
    return {
        "cpu_ms_median_max": round(statistics.median(by_max), 2),
        "cpu_ms_median_argmax": round(statistics.median(by_argmax), 2),
        "cpu_ms_total_max": round(sum(by_max), 1),
        "cpu_ms_total_argmax": round(sum(by_argmax), 1),
        "ratio_argmax_over_max_median": round(statistics.median(ratio), 2),
        "identical": True,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default=str(ROOT / "data/maps/full-1/versions/0001"))
    ap.add_argument("--scene", default=str(ROOT / "data/scenes/full-1"))
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--queries", type=int, default=20)
    ap.add_argument("--out", default=str(ROOT / "bench/results/matching.json"))
    args = ap.parse_args()
    bundle, scene = Path(args.bundle), Path(args.scene)
    if not (bundle / "database.db").is_file():
        ap.error(f"no map bundle at {bundle}: build one first, e.g. `indoornav build "
                 f"{scene}/images --map full-1` with INDOORNAV_HOME=data")  # fmt: skip
    load0 = [round(v, 2) for v in os.getloadavg()]
    res = {
        "machine": {"cpus": os.cpu_count(), "load_average_at_start": load0},
        "bundle": str(bundle.relative_to(ROOT) if bundle.is_relative_to(ROOT) else bundle),
    }
    desc = _descriptors(bundle)
    res["mapping_pairs"] = mapping_part(desc, args.pairs)
    res["localization_top_two"] = localization_part(bundle, scene, args.queries)
    res["retrieval_words"] = words_part(desc[:300])
    res["machine"]["load_average_at_end"] = [round(v, 2) for v in os.getloadavg()]
    print(f"load average {load0} at the start, {res['machine']['load_average_at_end']} at the end")
    print("| step | cases | CPU ms median, by max | by argmax | ratio (median) | identical |")
    print("|---|---|---|---|---|---|")
    for name, key, n in (("map building: a pair", "mapping_pairs", "pairs"),
                         ("localisation: top_two", "localization_top_two", "queries")):  # fmt: skip
        r = res[key]
        print(f"| {name} | {r[n]} | {r['cpu_ms_median_max']} | {r['cpu_ms_median_argmax']} | "
              f"{r['ratio_argmax_over_max_median']} | {r['identical']} |")  # fmt: skip
    w = res["retrieval_words"]
    print(f"| retrieval words: k-means of {w['descriptors']} descriptors, {w['words']} words "
          f"(CPU s) | 3 seeds | {w['cpu_s_median']} | scipy kmeans2 {w['cpu_s_median_scipy']} | "
          f"{w['cpu_s_median_scipy'] / w['cpu_s_median']:.1f} | error "
          f"{[r['error'] for r in w['rows']]} vs {[r['error_scipy'] for r in w['rows']]} |")  # fmt: skip
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
