"""`indoornav build PHOTOS_DIR --map ID [--gcp FILE] [--window N]`: build and publish a map.

The same job as an upload through the API, run in this process: the photos are stored as a
photo set of the map (where route instructions read their photos), then the worker's own
handler (workers/handlers.py) builds the map and its navigation in the scratch space and
publishes the version to the object store the settings name (a local directory under
INDOORNAV_HOME by default), holding the map's lease so that no queued job runs on the map
meanwhile. With RAY_ADDRESS set the parallel steps run on that Ray cluster; without it a
local Ray starts.
"""

from __future__ import annotations

import json
import sys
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
    p.add_argument("--window", type=int, default=None, help="sequential matching window (8)")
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


class ConsoleRecords:
    """The job records of a job run by the command line: progress as one bar on stderr
    (stdout stays clean for --json), log lines above it. Nothing is kept."""

    def __init__(self):
        self.bar = None

    def _bar(self):
        from tqdm import tqdm

        if self.bar is None:
            fmt = "{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]"
            self.bar = tqdm(total=1.0, file=sys.stderr, bar_format=fmt, desc="job")
        return self.bar

    def log(self, job_id: str, line: str) -> None:
        self._bar().write(line, file=sys.stderr)

    def start(self, job_id: str) -> int:
        return 1

    def progress(self, job_id: str, stage: str, progress: float, line: str | None = None) -> None:
        bar = self._bar()
        bar.set_description_str(stage, refresh=False)
        bar.n = min(1.0, max(0.0, progress))
        bar.refresh()
        if line:
            self.log(job_id, line)

    def succeed(self, job_id: str, result: dict) -> None:
        self.close()

    def is_cancelled(self, job_id: str) -> bool:
        return False  # Ctrl-C stops the command itself

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def run_job(mode: str, map_id: str, args, wait_s: float = 3600.0) -> dict:
    """Store the photo set, then run the build or grow job on it as a worker would; the
    result as the job records it, with the summary's fields at the top level."""
    from contracts import mapstore
    from contracts.settings import get_settings
    from contracts.storage import open_store
    from indoornav.cli import UserError
    from pipeline.mapping.build import BuildError, resolve_photos
    from workers.handlers import JobContext, JobFailed, run_build

    options = build_options(args)
    settings = get_settings()
    store = open_store(settings)
    if mode in ("grow", "refresh") and mapstore.current(store, map_id) is None:
        raise UserError(f"map {map_id!r} has no published version (build it first)")
    try:
        photos = resolve_photos(args.photos_dir)
    except BuildError as exc:
        raise UserError(str(exc)) from None
    gcp = Path(args.gcp).read_bytes() if args.gcp else None
    msg = mapstore.accept_photoset(
        store, map_id, mode, [mapstore.Photo(n, Path(p).read_bytes) for n, p in photos], gcp=gcp
    )
    records = ConsoleRecords()
    try:
        result = run_build(msg, JobContext(records, msg.job_id), settings, options=options,
                           wait_s=wait_s)  # fmt: skip
    except (JobFailed, mapstore.MapBusy) as exc:
        raise UserError(str(exc)) from None
    finally:
        records.close()
    out = {"map_id": map_id, "version": result["version"], **result["summary"]}
    out["navigation"] = result.get("navigation")
    out.pop("bundle_dir", None)
    return out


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
    nav = s.get("navigation") or {}
    if nav.get("available") is False:
        print(f"  no navigation: {nav.get('reason')} (routes answer 503 for this version)")
    for f in s["failures"]:
        print(f"  failed: {f['name']}: {f['reason']}")
    for w in s["warnings"]:
        print(f"  warning: {w}")
    ch = s.get("change")
    if ch:
        print(
            f"  refresh: {ch['points_retired']} of {ch['points_old']} old points retired "
            f"(the new photos looked at {ch['points_looked_at']} and never saw them), "
            f"{len(ch['photos_retired'])} photo(s) retired"
        )
        for name, why in ch["photos_retired"].items():
            print(f"  retired: {name}: {why}")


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
    map_id = checked_inputs(args)
    print_summary(run_job("build", map_id, args), args.json)
    return 0
