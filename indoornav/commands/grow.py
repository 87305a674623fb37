"""`indoornav grow ID PHOTOS_DIR [--gcp FILE]`: add a photo set to the current map version
and publish the result as a new version. A set that does not connect is refused (exit 2)
and the map is left unchanged. Runs the worker's grow job in this process, as
`indoornav build` does (indoornav/commands/build.py)."""

from __future__ import annotations

from indoornav.commands.build import add_build_options, checked_inputs, print_summary, run_job


def register_onto_map(sub, mode: str, help: str, photos_help: str) -> None:
    """A command that runs job `mode` (grow, refresh) on an existing map with new photos."""
    p = sub.add_parser(mode, help=help)
    p.add_argument("map_id", help="map id")
    p.add_argument("photos_dir", help=photos_help)
    p.add_argument("--gcp", default=None, help="ground control points CSV for the new photos")
    add_build_options(p)

    def run(args) -> int:
        map_id = checked_inputs(args)
        print_summary(run_job(mode, map_id, args), args.json)
        return 0

    p.set_defaults(func=run)


def register(sub) -> None:
    register_onto_map(sub, "grow", "add a photo set to an existing map", "directory of new photos")
