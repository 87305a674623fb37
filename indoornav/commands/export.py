"""`indoornav export ID [--model DIR] [--cloud F.ply] ...`: artefacts of the current map
version. Each artefact is one entry in EXPORTS: a flag, its help, and a writer
`write(bundle_dir, dest) -> None`; other parts add theirs the same way."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Export:
    flag: str
    metavar: str
    help: str
    write: Callable[[Path, Path], None]


def _write_model(bundle: Path, dest: Path) -> None:
    """The geo-referenced model in COLMAP's binary format (image names as uploaded)."""
    from pipeline import mapbundle

    dest.mkdir(parents=True, exist_ok=True)
    for f in sorted((bundle / mapbundle.MODEL_DIR).iterdir()):
        if f.is_file():
            shutil.copyfile(f, dest / f.name)


def _write_cloud(bundle: Path, dest: Path) -> None:
    """The sparse point cloud (world frame, colours) as binary PLY."""
    import pycolmap

    from pipeline import mapbundle

    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".part")
    pycolmap.Reconstruction(bundle / mapbundle.MODEL_DIR).export_PLY(str(tmp))
    tmp.replace(dest)


def _write_nav(name: str) -> Callable[[Path, Path], None]:
    """A navigation export (pipeline.navigation): floorplan.geojson or navmesh.obj."""

    def write(bundle: Path, dest: Path) -> None:
        from indoornav.commands.route import load_navigation

        # A local bundle is .../maps/<id>/versions/<version>, a fetched one .../<id>/<version>.
        up = bundle.parent
        map_id = up.parent.name if up.name == "versions" else up.name
        nav = load_navigation(map_id, bundle, bundle.name)
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(dest.name + ".part")
        nav.export(name, tmp)
        tmp.replace(dest)

    return write


EXPORTS: list[Export] = [
    Export(
        "--model",
        "DIR",
        "the model in COLMAP's format (pycolmap.Reconstruction(DIR))",
        _write_model,
    ),
    Export("--cloud", "F.ply", "the point cloud as PLY", _write_cloud),
    Export(
        "--floorplan",
        "F.geojson",
        "the floor plan: boundary, obstacles (height_m), walkable, unknown (never seen), "
        "plan coordinates [x, z]",
        _write_nav("floorplan.geojson"),
    ),
    Export(
        "--navmesh",
        "F.obj",
        "the navigation mesh (walkable area shrunk by the agent radius) as OBJ",
        _write_nav("navmesh.obj"),
    ),
]


def register(sub) -> None:
    p = sub.add_parser("export", help="export artefacts of the current map version")
    p.add_argument("map_id", help="map id")
    p.add_argument("--version", default=None, help="a version id (default: the current one)")
    for e in EXPORTS:
        p.add_argument(e.flag, metavar=e.metavar, default=None, help=e.help)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_export)


def _export(args) -> int:
    from indoornav.cli import UserError
    from indoornav.commands.localize import resolve_bundle

    wanted = [(e, getattr(args, e.flag.lstrip("-").replace("-", "_"))) for e in EXPORTS]
    wanted = [(e, v) for e, v in wanted if v]
    if not wanted:
        raise UserError(
            "nothing to export: give at least one of " + ", ".join(e.flag for e in EXPORTS)
        )
    bundle, version = resolve_bundle(args.map_id, args.version)
    written = {}
    for e, dest in wanted:
        e.write(Path(bundle), Path(dest))
        written[e.flag.lstrip("-")] = str(dest)
    if args.json:
        print(json.dumps({"map_id": args.map_id, "version": version, "written": written}))
    else:
        for k, v in written.items():
            print(f"{k}: {v}")
    return 0
