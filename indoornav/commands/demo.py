"""`indoornav demo`: a complete run on a rendered scene.

This first version renders the scene (reused when it exists) and writes its contact sheet;
building, serving and the addresses of the pages join as those parts land.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="render a scene and run the system on it")
    p.add_argument("--size", choices=["small", "full"], default="full")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from pipeline.scene.generate import generate

    home = Path(os.environ.get("INDOORNAV_HOME", "./data"))
    scene_dir = home / "scenes" / f"{args.size}-{args.seed}"
    meta = generate(scene_dir, seed=args.seed, size=args.size)
    summary = {
        "scene": str(scene_dir),
        "photos": meta["counts"]["images"],
        "queries": meta["counts"]["queries"],
        "contact_sheet": str(scene_dir / "contact_sheet.png"),
    }
    print(json.dumps(summary) if args.json else "\n".join(f"{k}: {v}" for k, v in summary.items()))
    return 0
