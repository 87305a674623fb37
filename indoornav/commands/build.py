"""`indoornav build PHOTOS_DIR --map ID [--gcp FILE] [--window N]`: build and publish a map.

The bundle is built in the scratch space, then published to the object store the settings
name (a local directory under INDOORNAV_HOME by default). With RAY_ADDRESS set the parallel
steps run on that Ray cluster; without it a local Ray starts.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("build", help="build a map from photos (capture order = file-name order)")
    p.add_argument("photos_dir", help="directory of photos")
    p.add_argument("--map", required=True, dest="map_id", help="map id")
    p.add_argument("--gcp", default=None, help="ground control points CSV (image,x,y,z)")
    add_build_options(p)
    p.set_defaults(func=_build)


def add_build_options(p) -> None:
    p.add_argument("--window", type=int, default=None, help="sequential matching window (15)")
    p.add_argument(
        "--pairs",
        choices=["windowed", "windowed+retrieval", "exhaustive"],
        default=None,
        help="pair selection (default windowed+retrieval; exhaustive below 40 photos)",
    )
    p.add_argument("--max-side", type=int, default=None, help="long side photos are described at")
    p.add_argument("--max-features", type=int, default=None, help="SIFT features per photo")
    p.add_argument(
        "--camera",
        default=None,
        help="known intrinsics instead of EXIF: MODEL:p1,p2,... e.g. PINHOLE:535.4,539.2,320.1,247.6",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def build_options(args):
    """BuildOptions from the shared command-line flags."""
    from indoornav.cli import UserError
    from pipeline.mapping import BuildOptions
    from pipeline.mapping.database import CameraSpec
    from pipeline.mapping.pairs import PairMode

    o = BuildOptions()
    pairs = o.pairs
    if args.window is not None:
        if args.window < 1:
            raise UserError("--window must be at least 1")
        pairs = replace(pairs, window=args.window)
    if args.pairs:
        pairs = replace(pairs, mode=PairMode(args.pairs))
    feats = o.features
    if args.max_side:
        feats = replace(feats, max_long_side=args.max_side)
    if args.max_features:
        feats = replace(feats, max_num_features=args.max_features)
    camera = None
    if args.camera:
        try:
            model, params = args.camera.split(":", 1)
            camera = CameraSpec(model.strip().upper(), tuple(float(x) for x in params.split(",")))
        except ValueError:
            raise UserError(f"--camera: expected MODEL:p1,p2,..., got {args.camera!r}") from None
    return replace(o, pairs=pairs, features=feats, camera=camera)


class StderrProgress:
    """One tqdm bar per stage, on stderr (stdout stays clean for --json)."""

    def __init__(self):
        self.bar = None
        self.stage = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        from tqdm import tqdm

        if stage != self.stage or (total and self.bar is not None and self.bar.total != total):
            self.close()
            self.stage = stage
            self.bar = tqdm(total=total or None, desc=stage, file=sys.stderr, leave=True)
        if self.bar is not None and total:
            self.bar.n = done
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    s = summary
    print(
        f"map {s['map_id']} version {s['version']}: {s['photos_registered']}/{s['photos_given']} "
        f"photos registered, {s['points']} points, {s['fragments']} fragment(s), "
        f"reprojection error {s['mean_reprojection_error_px']:.2f} px, "
        f"{'metric' if s['metric'] else 'NOT metric (no GCPs: up-aligned, scale assumed)'}, "
        f"{s['timings_s'].get('total', 0):.0f} s"
    )
    for f in s["failures"]:
        print(f"  failed: {f['name']}: {f['reason']}")
    for w in s["warnings"]:
        print(f"  warning: {w}")


def scratch_dir(prefix: str) -> Path:
    from contracts.settings import get_settings

    root = get_settings().scratch
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(dir=root, prefix=prefix))


def checked_inputs(args) -> str:
    """The map id of a build or grow command, once the id, the photo directory and the GCP
    file (when given) are checked; bad ones are a UserError."""
    from contracts.schemas import check_map_id
    from indoornav.cli import UserError

    try:
        map_id = check_map_id(args.map_id)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if not Path(args.photos_dir).is_dir():
        raise UserError(f"photo directory not found: {args.photos_dir}")
    if args.gcp and not Path(args.gcp).is_file():
        raise UserError(f"GCP file not found: {args.gcp}")
    return map_id


def _build(args) -> int:
    from contracts.settings import get_settings
    from contracts.storage import open_store
    from indoornav.cli import UserError
    from pipeline import mapbundle
    from pipeline.mapping import build_map
    from pipeline.mapping.build import BuildError

    map_id = checked_inputs(args)
    options = build_options(args)
    work = scratch_dir(f"build-{map_id}-")
    progress = StderrProgress()
    try:
        try:
            summary = build_map(
                args.photos_dir, work / "bundle", gcp=args.gcp, options=options, progress=progress
            )
        except (BuildError, ValueError) as exc:
            raise UserError(str(exc)) from None
        finally:
            progress.close()
        version = mapbundle.publish(open_store(get_settings()), map_id, summary.bundle_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = {"map_id": map_id, "version": version, **summary.to_json()}
    out.pop("bundle_dir", None)
    print_summary(out, args.json)
    return 0
