"""`indoornav grow ID PHOTOS_DIR [--gcp FILE]`: add a photo set to the current map version
and publish the result as a new version. A set that does not connect is refused (exit 2)
and the map is left unchanged."""

from __future__ import annotations

import shutil
from dataclasses import replace

from indoornav.commands.build import (
    StderrProgress,
    add_build_options,
    build_options,
    checked_inputs,
    print_summary,
    scratch_dir,
)


def register(sub) -> None:
    p = sub.add_parser("grow", help="add a photo set to an existing map")
    p.add_argument("map_id", help="map id")
    p.add_argument("photos_dir", help="directory of new photos")
    p.add_argument("--gcp", default=None, help="ground control points CSV for the new photos")
    add_build_options(p)
    p.set_defaults(func=_grow)


def _grow(args) -> int:
    from contracts.settings import get_settings
    from contracts.storage import NotFound, open_store
    from indoornav.cli import UserError
    from pipeline import mapbundle
    from pipeline.mapping import grow_map
    from pipeline.mapping.build import BuildError
    from pipeline.mapping.grow import GrowOptions

    map_id = checked_inputs(args)
    store = open_store(get_settings())
    base_version = mapbundle.current(store, map_id)
    if base_version is None:
        raise UserError(f"map {map_id!r} has no published version (build it first)")
    options = replace(GrowOptions(), build=build_options(args))
    work = scratch_dir(f"grow-{map_id}-")
    progress = StderrProgress()
    try:
        try:
            base = mapbundle.fetch(store, map_id, base_version, work / "base")
        except NotFound as exc:
            raise UserError(str(exc)) from None
        try:
            summary = grow_map(
                base, args.photos_dir, work / "bundle", gcp=args.gcp, options=options,
                progress=progress,
            )  # fmt: skip
        except (BuildError, ValueError) as exc:
            raise UserError(str(exc)) from None
        finally:
            progress.close()
        version = mapbundle.publish(store, map_id, summary.bundle_dir)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    out = {"map_id": map_id, "version": version, "grown_from": base_version, **summary.to_json()}
    out.pop("bundle_dir", None)
    print_summary(out, args.json)
    return 0
