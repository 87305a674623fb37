"""Render the `varied` scenes of the navigation benchmark and build their maps, reusing
what exists (both steps are slow: about 1 s a photo to render and 1.5 s to map on 2 cores).

    RAY_AUTH_MODE=disabled .venv/bin/python bench/navigation_scenes.py --seeds 1-10

Scenes go to data/scenes/varied-N, map bundles to data/navbench/varied-N/map (git-ignored).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.mapping import BuildOptions, build_map  # noqa: E402
from pipeline.scene.generate import generate  # noqa: E402


def parse_seeds(text: str) -> list[int]:
    """ "1-4,7" -> [1, 2, 3, 4, 7]."""
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def scene_dir(seed: int) -> Path:
    return ROOT / "data" / "scenes" / f"varied-{seed}"


def map_dir(seed: int) -> Path:
    return ROOT / "data" / "navbench" / f"varied-{seed}" / "map"


def ensure(seed: int) -> dict:
    """The scene of `seed` rendered and its map built (each reused when complete)."""
    scene = scene_dir(seed)
    t = time.perf_counter()
    generate(scene, seed=seed, size="varied", contact_sheet=False)
    render_s = time.perf_counter() - t
    bundle = map_dir(seed)
    done = bundle.parent / "map_summary.json"  # written last: the build is complete
    if not done.is_file():
        if bundle.exists():
            shutil.rmtree(bundle)
        t = time.perf_counter()
        s = build_map(scene / "images", bundle, gcp=scene / "ground_truth/gcp.csv",
                      options=BuildOptions())  # fmt: skip
        summary = {
            "photos": s.photos_given,
            "registered": s.photos_registered,
            "fragments": s.fragments,
            "metric": s.metric,
            "wall_s": round(time.perf_counter() - t, 1),
        }
        done.write_text(json.dumps(summary))
    summary = json.loads(done.read_text())
    print(f"varied-{seed}: render {render_s:.0f} s, map {summary}", file=sys.stderr, flush=True)
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-10")
    args = ap.parse_args()
    for seed in parse_seeds(args.seeds):
        ensure(seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
