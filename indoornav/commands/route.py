"""`indoornav route ID --from X,Y,Z|POI|PHOTO --to X,Y,Z|POI|PHOTO [--heading DEG]
[--avoid stairs]`.

Plans a route on the map's current version (or --version), as `/route` answers it. An end
given as a photo file is localised first (its position; for --from also its heading).
With --out DIR it also writes the instruction images (`instruction_NN.jpg`) and the
minimap (`minimap.png`). A position with a negative first coordinate needs the `=` form:
`--from=-1.5,0,2`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("route", help="shortest route with turn-by-turn instructions")
    p.add_argument("map_id", metavar="ID")
    p.add_argument("--from", dest="start", required=True, metavar="X,Y,Z|POI|PHOTO")
    p.add_argument("--to", dest="goal", required=True, metavar="X,Y,Z|POI|PHOTO")
    p.add_argument("--heading", type=float, default=None, metavar="DEG",
                   help="the user's heading at the start, atan2(dz, dx) in degrees")  # fmt: skip
    p.add_argument("--avoid", action="append", default=[], choices=["stairs"],
                   help="a connector kind the route must not use (an accessible route)")  # fmt: skip
    p.add_argument("--version", default=None, help="map version (default: the current one)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write instruction images and the minimap here")  # fmt: skip
    p.add_argument("--photos", default=None, metavar="DIR",
                   help="read map photos from DIR instead of the store")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_route)


def _parse_xyz(text: str) -> list[float] | None:
    parts = text.split(",")
    if len(parts) != 3:
        return None
    try:
        return [float(v) for v in parts]
    except ValueError:
        return None


def _end(text: str, bundle: Path, version: str, what: str):
    """(position or POI id, heading or None) of one end of the route."""
    from indoornav.cli import UserError

    xyz = _parse_xyz(text)
    if xyz is not None:
        return xyz, None
    path = Path(text)
    if path.suffix.lower() in (".jpg", ".jpeg", ".png") or path.is_file():
        if not path.is_file():
            raise UserError(f"--{what}: no photo {text!r}")
        try:
            from pipeline.localization.localizer import Localizer
        except ImportError as exc:
            raise UserError(
                f"--{what}: a photo needs localisation, which is missing: {exc}"
            ) from None
        print(f"route: localising {path.name}", file=sys.stderr)
        with Localizer(bundle, version) as loc:
            ans = loc.localize(path.read_bytes(), name=path.name)
        if not ans.get("found"):
            raise UserError(
                f"--{what}: photo {path.name} was not found in the map: {ans.get('reason')}"
            )
        return list(ans["position"]), ans.get("heading_deg")
    return text, None  # a POI id


def _operator_pois(map_id: str) -> list[dict]:
    """The operator's POIs of the map (stored beside its versions: contracts.mapstore)."""
    from contracts import mapstore
    from contracts.settings import get_settings
    from contracts.storage import open_store

    try:
        raw = mapstore.read_pois(open_store(get_settings()), map_id)
        return [p for p in raw if isinstance(p, dict) and "id" in p and "position" in p]
    except ValueError:
        print(f"route: {map_id}: operator POIs are unreadable; ignored", file=sys.stderr)
        return []


def _photo_source(map_id: str, photos_dir: str | None):
    from pipeline.navigation.service import photos_from_dir

    if photos_dir:
        return photos_from_dir(photos_dir)
    from contracts import mapstore
    from contracts.settings import get_settings
    from contracts.storage import open_store

    store = open_store(get_settings())
    index: dict[str, str] = {}

    def read(name: str) -> bytes:
        if not index:
            index.update(mapstore.photo_index(store, map_id))
        if name not in index:
            raise KeyError(name)
        return store.get_bytes(index[name])

    return read


def load_navigation(map_id: str, bundle: Path, version: str):
    """The version's navigation; a version published without one (built by a path that
    skipped the navigation step) gets it built once into the scratch space, never into the
    published bundle."""
    from contracts.settings import get_settings
    from indoornav.cli import UserError
    from pipeline.navigation.service import Navigation, NavigationMissing

    try:
        return Navigation.load(bundle, version=version)
    except NavigationMissing:
        pass
    cache = get_settings().scratch / "nav" / map_id / version
    try:
        return Navigation.load(cache, version=version)
    except NavigationMissing:
        pass
    from pipeline.navigation.build import build_navigation
    from pipeline.navigation.floorplan import FloorplanError

    print(f"navigation: building the floor plan and mesh of {map_id} {version}", file=sys.stderr)
    try:
        report = build_navigation(cache, source=bundle)
    except FloorplanError as exc:
        raise UserError(f"map {map_id!r} {version}: no navigation: {exc}") from None
    if not report.get("available", True):
        raise UserError(f"map {map_id!r} {version}: no navigation: {report.get('reason')}")
    return Navigation.load(cache, version=version)


def _route(args) -> int:
    from indoornav.cli import UserError
    from indoornav.commands.localize import resolve_bundle
    from pipeline.navigation.route import RouteError

    bundle, version = resolve_bundle(args.map_id, args.version)
    nav = load_navigation(args.map_id, bundle, version)
    start, heading = _end(args.start, bundle, version, "from")
    goal, _ = _end(args.goal, bundle, version, "to")
    if args.heading is not None:
        heading = args.heading
    try:
        r = nav.route(start, goal, heading_deg=heading, pois=_operator_pois(args.map_id),
                      avoid=args.avoid)  # fmt: skip
    except RouteError as exc:
        raise UserError(str(exc)) from None
    answer = nav.route_answer(r)
    answer["map_version"] = version
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        photos = _photo_source(args.map_id, args.photos)
        for i, ins in enumerate(answer["instructions"]):
            ins["image"] = None
            if not nav.has_image(r, i):
                continue
            try:
                p = out / f"instruction_{i:02d}.jpg"
                p.write_bytes(nav.instruction_image(r, i, photos))
                ins["image"] = str(p)
                ins["photo"] = nav.views.names[r.photos[i]]
            except KeyError as exc:
                print(f"route: instruction {i}: no image: {exc}", file=sys.stderr)
        (out / "minimap.png").write_bytes(nav.minimap(r))
        answer["minimap"] = str(out / "minimap.png")
        if len(nav.levels) > 1:  # a top view of each floor the route walks
            walked = dict.fromkeys(i["level"] for i in answer["instructions"])
            answer["minimaps"] = {}
            for lv in walked:
                p = out / f"minimap_level{lv}.png"
                p.write_bytes(nav.minimap(r, level=lv))
                answer["minimaps"][lv] = str(p)
        print(f"route: images and minimap written to {out}", file=sys.stderr)
    if args.json:
        print(json.dumps(answer))
    else:
        flag = " (partial: " + answer["reason"] + ")" if answer.get("partial") else ""
        if answer.get("avoid_failed"):
            flag += f" ({answer['reason']}: this route takes them)"
        print(
            f"route: {answer['length_m']:.2f} m, {len(answer['instructions'])} instructions{flag}"
        )
        floors = len(nav.levels) > 1
        for i, ins in enumerate(answer["instructions"]):
            x, _, z = ins["position"]
            where = f", floor {ins['level']}" if floors else ""
            print(f"{i + 1:2d}. [{ins['action']}] {ins['text']}  at ({x:.2f}, {z:.2f}{where})")
    return 0
