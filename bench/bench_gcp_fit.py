"""GCP fit: the most inliers (the rule before) against MSAC on each consensus's refit
(pipeline/mapping/georef.robust_similarity now), on maps already built.

    .venv/bin/python bench/bench_gcp_fit.py [BUNDLE[=SCENE] ...] [--out bench/results/gcp_fit.json]

Each bundle is fitted to its scene's GCP file (data/scenes/<scene>/ground_truth/gcp.csv;
the scene is the bundle's parent directory name, or SCENE), as built, and with
Gaussian noise of 1, 2 and 3 cm added to the GCPs (5 draws each, seeded): the GCPs each
rule rejects and every camera's centre error against ground truth in the fitted frame.
Without bundles: every data/navbench/*/map. The rendered scenes' GCPs are exact, so a
rejection there is a photo the map placed wrongly; the noise shows what each rule does
with GCPs measured the way a person measures them.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import mapbundle  # noqa: E402
from pipeline.mapping.georef import (  # noqa: E402
    camera_centres,
    read_gcp_csv,
    robust_similarity,
    umeyama,
)

THRESHOLD_M = 0.1  # GeorefOptions.gcp_inlier_threshold_m
NOISE_M = (0.0, 0.01, 0.02, 0.03)
DRAWS = 5


def most_inliers(src: np.ndarray, dst: np.ndarray, threshold: float):
    """The rule before: the triplet with the most inliers (ties: lower truncated residual
    sum), refitted on them, re-scored once."""
    n = len(src)
    best_key, best_mask = None, np.ones(n, bool)
    for sub in itertools.combinations(range(n), 3):
        s = src[list(sub)]
        if np.linalg.matrix_rank(s - s.mean(0), tol=1e-6 * (1 + np.abs(s).max())) < 2:
            continue
        T = umeyama(s, dst[list(sub)])
        res = np.linalg.norm(T.apply(src) - dst, axis=1)
        mask = res < threshold
        key = (int(mask.sum()), -float(np.sum(np.minimum(res, threshold))))
        if best_key is None or key > best_key:
            best_key, best_mask = key, mask
    T = umeyama(src[best_mask], dst[best_mask])
    mask = np.linalg.norm(T.apply(src) - dst, axis=1) < threshold
    if mask.sum() >= 3 and not np.array_equal(mask, best_mask):
        T = umeyama(src[mask], dst[mask])
    else:
        mask = best_mask
    return T, mask


RULES = {"most_inliers": most_inliers, "msac": robust_similarity}


def run(bundles: list[str]) -> dict:
    rng = np.random.default_rng(0)
    rows = []
    for arg in bundles:
        b, _, name = arg.partition("=")
        b = Path(b)
        scene = ROOT / "data" / "scenes" / (name or b.parent.name)
        truth = {
            d["name"]: np.array(d["position"])
            for d in json.loads((scene / "ground_truth" / "images.json").read_text())
        }
        c = camera_centres(mapbundle.load(b).reconstruction())
        gcps = [g for g in read_gcp_csv(scene / "ground_truth" / "gcp.csv") if g.name in c]
        names = sorted(n for n in c if n in truth)
        cams, true = np.array([c[n] for n in names]), np.array([truth[n] for n in names])
        src = np.array([c[g.name] for g in gcps])
        exact = np.array([g.xyz for g in gcps])
        for sigma in NOISE_M:
            for draw in range(DRAWS if sigma else 1):
                dst = exact + rng.normal(0.0, sigma, exact.shape)
                row = {"map": str(b), "noise_m": sigma, "draw": draw, "gcps": len(gcps)}
                for rule, fit in RULES.items():
                    T, mask = fit(src, dst, THRESHOLD_M)
                    e = np.linalg.norm(T.apply(cams) - true, axis=1)
                    row[rule] = {
                        "rejected": [g.name for g, k in zip(gcps, mask, strict=True) if not k],
                        "median_m": round(float(np.median(e)), 4),
                        "p95_m": round(float(np.percentile(e, 95)), 4),
                    }
                rows.append(row)
    summary = []
    for sigma in NOISE_M:
        sel = [r for r in rows if r["noise_m"] == sigma]
        s = {"noise_m": sigma, "fits": len(sel)}
        for rule in RULES:
            med = [r[rule]["median_m"] for r in sel]
            s[rule] = {
                "rejected": sum(len(r[rule]["rejected"]) for r in sel),
                "median_m_mean": round(float(np.mean(med)), 4),
                "median_m_worst": round(float(np.max(med)), 4),
            }
        s["differ"] = sum(r["most_inliers"]["rejected"] != r["msac"]["rejected"] for r in sel)
        summary.append(s)
    return {"rows": rows, "summary": summary}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("bundles", nargs="*")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "gcp_fit.json")
    a = ap.parse_args()
    bundles = a.bundles or sorted(str(p) for p in (ROOT / "data" / "navbench").glob("*/map"))
    load = [round(v, 2) for v in os.getloadavg()]
    res = run(bundles)
    print(
        f"{'noise':>6} {'fits':>5} | {'rule':13} {'rejected':>8} {'median mean':>12} "
        f"{'median worst':>13} | differ"
    )
    for s in res["summary"]:
        for rule in RULES:
            r = s[rule]
            print(
                f"{s['noise_m']:6.2f} {s['fits']:5d} | {rule:13} {r['rejected']:8d} "
                f"{r['median_m_mean']:12.4f} {r['median_m_worst']:13.4f} | {s['differ']}"
            )
    for row in res["rows"]:
        if row["noise_m"] == 0:
            print(
                f"  {row['map']}: most inliers rejects {row['most_inliers']['rejected']} "
                f"({row['most_inliers']['median_m']} m), MSAC {row['msac']['rejected']} "
                f"({row['msac']['median_m']} m)"
            )
    out = {"machine": platform.node(), "load_average_start": load, **res}
    a.out.write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
