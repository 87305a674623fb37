"""Scene rendering: wall time of a fresh render per size, per stage and per photo.

    .venv/bin/python bench/bench_scene.py [--sizes small,full] [--repeat 1]

Renders into a temporary directory (never reusing a render), prints a table and writes
bench/results/scene.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.scene.generate import generate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="small,full")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "scene.json"))
    args = ap.parse_args()
    rows = []
    for size in args.sizes.split(","):
        walls, metas = [], []
        for _ in range(args.repeat):
            with tempfile.TemporaryDirectory() as d:
                t = time.perf_counter()
                meta = generate(Path(d) / size, seed=args.seed, size=size)
                walls.append(time.perf_counter() - t)
                metas.append(meta)
        m = metas[-1]
        n = m["counts"]["images"] + m["counts"]["queries"]
        rows.append(
            {
                "size": size,
                "photos": m["counts"]["images"],
                "queries": m["counts"]["queries"],
                "wall_s_median": round(statistics.median(walls), 2),
                "wall_s_runs": [round(w, 2) for w in walls],
                "per_photo_s": round(statistics.median(walls) / n, 3),
                "stages_s": m["timings_s"],
            }
        )
    print(f"{'size':6} {'photos':>6} {'queries':>7} {'wall s':>8} {'s/photo':>8}  stages")
    for r in rows:
        print(
            f"{r['size']:6} {r['photos']:>6} {r['queries']:>7} {r['wall_s_median']:>8} {r['per_photo_s']:>8}  {r['stages_s']}"
        )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
                "rows": rows,
            },
            indent=1,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
