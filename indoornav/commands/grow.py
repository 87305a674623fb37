"""`indoornav grow ID PHOTOS_DIR [--gcp FILE]`: add a photo set to the current map version
and publish the result as a new version. A set that does not connect is refused (exit 2)
and the map is left unchanged. Runs the worker's grow job in this process, as
`indoornav build` does (indoornav/commands/build.py)."""

from __future__ import annotations

from indoornav.commands.build import add_build_options, checked_inputs, print_summary, run_job


def register(sub) -> None:
    p = sub.add_parser("grow", help="add a photo set to an existing map")
    p.add_argument("map_id", help="map id")
    p.add_argument("photos_dir", help="directory of new photos")
    p.add_argument("--gcp", default=None, help="ground control points CSV for the new photos")
    add_build_options(p)
    p.set_defaults(func=_grow)


def _grow(args) -> int:
    map_id = checked_inputs(args)
    print_summary(run_job("grow", map_id, args), args.json)
    return 0
