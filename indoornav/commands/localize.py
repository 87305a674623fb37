"""`indoornav localize ID PHOTO... [--json] [--version V] [--spot]`.

Loads the map's current version (or --version) once and localises every photo against it.
A photo that cannot be read is reported and skipped; the exit code is non-zero only when no
photo could be read at all or the map does not exist.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("localize", help="where was this photo taken? (position and heading)")
    p.add_argument("map_id", metavar="ID")
    p.add_argument("photos", nargs="+", metavar="PHOTO")
    p.add_argument("--version", default=None, help="map version (default: the current one)")
    p.add_argument(
        "--spot",
        action="store_true",
        help="the photos were taken at one spot: also print one combined position",
    )
    p.add_argument("--workers", type=int, default=0, help="matcher processes (default: cores)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_localize)


def resolve_bundle(map_id: str, version: str | None) -> tuple[Path, str]:
    """The local bundle directory of a map version, fetched from the store when needed."""
    from contracts import mapstore
    from contracts.settings import get_settings
    from contracts.storage import NotFound, open_store
    from indoornav.cli import UserError
    from pipeline import mapbundle

    settings = get_settings()
    store = open_store(settings)
    try:
        version = version or mapstore.current(store, map_id)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if version is None:
        raise UserError(f"map {map_id!r} has no published version (build it first)")
    try:
        local = mapstore.local_bundle(store, map_id, version)
    except NotFound as exc:
        raise UserError(str(exc)) from None
    if local is not None:
        return local, version
    dest = settings.scratch / "bundles" / map_id / version
    if not (dest / mapbundle.MANIFEST).exists():
        try:
            mapstore.fetch(store, map_id, version, dest)
        except NotFound as exc:
            raise UserError(str(exc)) from None
    return dest, version


def _localize(args) -> int:
    from indoornav.cli import UserError
    from pipeline.localization.localizer import Localizer, LocalizerConfig
    from pipeline.localization.multi import combine_at_spot
    from pipeline.localization.query import BadImage

    bundle, version = resolve_bundle(args.map_id, args.version)
    print(f"localize: loading map {args.map_id} version {version}", file=sys.stderr)
    results: list[dict] = []
    readable = 0
    with Localizer(bundle, version, LocalizerConfig(workers=args.workers)) as loc:
        for i, photo in enumerate(args.photos, 1):
            path = Path(photo)
            entry: dict = {"image": path.name}
            try:
                answer = loc.localize(path.read_bytes(), name=path.name)
                readable += 1
                entry.update(answer)
            except (OSError, BadImage) as exc:
                entry.update(found=False, reason=f"unreadable photo: {exc}", error=True)
                print(f"localize: {photo}: skipped: {exc}", file=sys.stderr)
            results.append(entry)
            state = (
                f"found at {entry['position']} heading {entry['heading_deg']}"
                if entry.get("found")
                else f"not found ({entry['reason']})"
            )
            print(f"localize: [{i}/{len(args.photos)}] {path.name}: {state}", file=sys.stderr)
    out: dict = {"results": results}
    if args.spot:
        out["combined"] = combine_at_spot([r for r in results if not r.get("error")])
    if args.json:
        print(json.dumps(out))
    else:
        for r in results:
            if r.get("found"):
                x, y, z = r["position"]
                print(
                    f"{r['image']}: x={x:.2f} y={y:.2f} z={z:.2f} m, heading "
                    f"{r['heading_deg']:.1f} deg, {r['inliers']} inliers, {r['elapsed_ms']:.0f} ms"
                )
            else:
                print(f"{r['image']}: not found: {r['reason']}")
        if args.spot:
            c = out["combined"]
            if c["found"]:
                print(f"combined ({len(c['photos_used'])} photos): {c['position']}")
            else:
                print(f"combined: not found: {c['reason']}")
    if readable == 0:
        raise UserError("no photo could be read")
    return 0
