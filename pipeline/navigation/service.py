"""The navigation of one map version, loaded once (query side).

    nav = Navigation.load(bundle_dir, version="0003")
    r = nav.route([x, y, z], "reading-area", heading_deg=90)   # a position or a POI id
    answer = nav.route_answer(r)            # the /route JSON without the URLs
    jpeg = nav.instruction_image(r, 1, photos)   # photos: name -> bytes
    png = nav.minimap(r)

Loads only the artefacts of `nav/` (see meshfile); never the build code or the COLMAP model.
"""

from __future__ import annotations

import io
import json
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely.geometry import MultiPolygon, Polygon

from pipeline import exif
from pipeline.geometry import level_of
from pipeline.navigation.instructions import Instruction, PhotoChooser, make_instructions
from pipeline.navigation.levels import Connector, MultiLevelRouter
from pipeline.navigation.meshfile import (
    FLOORPLAN,
    LEVELS,
    LEVELS_SCHEMA,
    NAVMESH,
    OBSTACLES_OBJ,
    POIS,
    VIEWS,
    NavMeshFormatError,
    load_floorplan_geojson,
    load_navmesh,
    load_unknown,
    navmesh_obj,
)
from pipeline.navigation.minimap import render_minimap
from pipeline.navigation.pois import load_pois
from pipeline.navigation.projection import draw_path, to_jpeg
from pipeline.navigation.route import Route, RouteError, Router
from pipeline.navigation.views import Views

# What a route can be asked to avoid (docs/navigation.md, "Floors"): the stairs, for an
# accessible route by lift.
AVOIDABLE = ("stairs",)

# A position this far below a floor is on it (m): route ends and POIs are given at a
# floor's nominal height, which the floor as mapped may exceed by centimetres.
FLOOR_TOLERANCE_M = 0.3

PhotoSource = Callable[[str], bytes]


class NavigationMissing(FileNotFoundError):
    """The map version has no navigation artefacts (built without them, or not metric)."""


def _shape_of(size: tuple[int, int], cam) -> bool:
    """Whether an image of `size` has the camera's aspect ratio (within 1%)."""
    return abs(size[0] / size[1] - cam.width / cam.height) <= 0.01 * cam.width / cam.height


def photos_from_dir(directory: str | Path) -> PhotoSource:
    """A photo source reading `directory/<name>`."""
    root = Path(directory)

    def read(name: str) -> bytes:
        path = root / name
        if not path.is_file():
            raise KeyError(name)
        return path.read_bytes()

    return read


@dataclass
class NavRoute:
    route: Route
    instructions: list[Instruction]
    heading_deg: float | None
    destination: str | None
    photos: dict[int, int | None] = field(default_factory=dict)  # instruction -> view
    # On a map of several floors: each instruction's leg (index into `legs`), and each leg's
    # level and plan path; the instruction's vertex indexes its leg. One leg on one floor.
    leg_of: list[int] = field(default_factory=list)
    legs: list[tuple[int, np.ndarray]] = field(default_factory=list)
    changes: list[dict] = field(default_factory=list)  # levels.level_change_instruction's
    connectors: list[Connector] = field(default_factory=list)  # used, in order
    avoid_failed: bool = False

    @property
    def plan(self) -> np.ndarray:
        return self.route.plan

    def where(self, i: int) -> tuple[int, np.ndarray]:
        """(level, plan path) instruction i is drawn on."""
        if not self.legs:
            return 0, self.plan
        return self.legs[self.leg_of[i]]


@dataclass
class Floor:
    """One level of the map: its router and plan, and its photos in its own frame (the
    floor at y = 0) for the instruction pictures."""

    level: int
    floor_y: float
    router: Router
    boundary: Polygon
    obstacles: list[tuple[Polygon, float]]
    walkable: Polygon | MultiPolygon
    unknown: Polygon | MultiPolygon
    views: Views | None
    chooser: PhotoChooser | None

    @classmethod
    def of(cls, level: int, floor_y: float, router: Router, plan: dict, views: Views | None):
        boundary, obstacles, walkable = load_floorplan_geojson(plan)
        chooser = PhotoChooser(views, obstacles) if views is not None and views.names else None
        return cls(level, floor_y, router, boundary, obstacles, walkable, load_unknown(plan),
                   views, chooser)  # fmt: skip


def plan_of_level(floorplan: dict, level: int) -> dict:
    """The features of one level (`properties.level`; a plan without it is level 0)."""
    feats = [f for f in floorplan["features"] if f["properties"].get("level", 0) == level]
    return {**floorplan, "features": feats}


class Navigation:
    def __init__(
        self,
        router: Router,
        floorplan: dict,
        views: Views | None,
        pois: list[dict],
        version: str | None = None,
        obstacles_obj: str | None = None,
        photo_rule: str = "coverage",
        levels: dict | None = None,
        routers: dict[int, Router] | None = None,
    ):
        """`levels` (nav/levels.json) and `routers` (one per level): a map of several
        floors; without them, one floor at y = 0 routed by `router`."""
        self._floorplan = floorplan
        self._pois = pois
        self.version = version
        self._obstacles_obj = obstacles_obj
        self.photo_rule = photo_rule
        self.views = views
        entries = (levels or {}).get("levels") or [{"level": 0, "floor_y": 0.0}]
        routers = routers or {0: router}
        self.floor_y = {int(e["level"]): float(e["floor_y"]) for e in entries}
        heights = sorted(self.floor_y.values())
        on = None
        if views is not None and len(entries) > 1:
            on = np.array([level_of(y, heights) for y in views.centers[:, 1]])
        self.floors: dict[int, Floor] = {}
        for k in sorted(self.floor_y):
            fy = self.floor_y[k]
            mine = views if on is None or views is None else views.on_floor(on == k, fy)
            plan = plan_of_level(floorplan, k) if len(entries) > 1 else floorplan
            self.floors[k] = Floor.of(k, fy, routers[k], plan, mine)
        self.connectors = [Connector.from_json(c) for c in (levels or {}).get("connectors", [])]
        self.multi = (
            MultiLevelRouter(routers, self.connectors, self.floor_y) if len(entries) > 1 else None
        )
        # The lowest floor's (a one-floor map's only one), as the rest of the service knows it.
        low = self.floors[min(self.floors)]
        self.router, self.boundary, self.walkable = low.router, low.boundary, low.walkable
        # Never seen by a camera: drawn on the minimap, never routed through (the walkable
        # area and so the mesh already leave it out). Empty for plans without it.
        self.unknown = low.unknown
        self.obstacles = low.obstacles
        self.chooser = low.chooser
        self._lock = threading.Lock()

    @classmethod
    def load(
        cls, bundle_dir: str | Path, version: str | None = None, method: str = "visibility"
    ) -> Navigation:
        root = Path(bundle_dir)
        if not (root / NAVMESH).is_file():
            raise NavigationMissing(f"{root} has no navigation ({NAVMESH}): build it first")
        mesh = load_navmesh(root / NAVMESH)
        floorplan = json.loads((root / FLOORPLAN).read_text())
        views = Views.load(root / VIEWS) if (root / VIEWS).is_file() else None
        obj = (root / OBSTACLES_OBJ).read_text() if (root / OBSTACLES_OBJ).is_file() else None
        levels, routers = None, None
        if (root / LEVELS).is_file():
            levels = json.loads((root / LEVELS).read_text())
            if levels.get("schema") != LEVELS_SCHEMA:
                raise NavMeshFormatError(f"{root / LEVELS}: not {LEVELS_SCHEMA}: rebuild it")
            routers = {int(e["level"]): Router(load_navmesh(root / e["navmesh"]), method)
                       for e in levels["levels"]}  # fmt: skip
        pois = load_pois(root / POIS)
        router = Router(mesh, method)
        return cls(router, floorplan, views, pois, version, obj, levels=levels, routers=routers)

    @property
    def levels(self) -> list[int]:
        return sorted(self.floors)

    def level_at(self, position) -> int:
        """The level of a world position [x, y, z] (a camera's or a point on a floor: one
        given at a floor's nominal height may lie a little below the floor as mapped)."""
        return level_of(float(position[1]) + FLOOR_TOLERANCE_M, sorted(self.floor_y.values()))

    # ---- data ------------------------------------------------------------------------------
    def pois(self) -> list[dict]:
        return list(self._pois)

    def floorplan_geojson(self) -> dict:
        return self._floorplan

    def export(self, name: str, path: str | Path) -> Path:
        """Write an export: floorplan.geojson, navmesh.obj or obstacles.obj."""
        path = Path(path)
        if name.endswith(".geojson"):
            path.write_text(json.dumps(self._floorplan))
        elif name == "navmesh.obj":
            floors = None
            if len(self.floors) > 1:
                floors = [(k, f.floor_y, f.router.mesh) for k, f in sorted(self.floors.items())]
            path.write_text(navmesh_obj(self.router.mesh, floors))
        elif name == "obstacles.obj" and self._obstacles_obj is not None:
            path.write_text(self._obstacles_obj)
        else:
            raise KeyError(f"no export {name!r} (floorplan.geojson, navmesh.obj, obstacles.obj)")
        return path

    # ---- routes ----------------------------------------------------------------------------
    def resolve(
        self, where, what: str, pois: list[dict] | None = None
    ) -> tuple[list[float], str | None]:
        """A position [x, y, z] or a POI id -> (position, name). `pois` (e.g. the
        operator's) override the map's POIs of the same id."""
        if isinstance(where, str):
            for p in [*(pois or []), *self._pois]:
                if p["id"] == where:
                    return list(p["position"]), p.get("name", where)
            known = ", ".join(sorted({p["id"] for p in [*(pois or []), *self._pois]})) or "none"
            raise RouteError(f"{what}: no POI {where!r} in this map (known: {known})")
        pos = [float(v) for v in where]
        if len(pos) != 3 or not all(math.isfinite(v) for v in pos):
            raise RouteError(f"{what}: a position is [x, y, z] in metres")
        return pos, None

    def route(
        self,
        start,
        goal,
        heading_deg: float | None = None,
        pois: list[dict] | None = None,
        avoid: Sequence[str] = (),
        connectors: Sequence[dict] = (),
    ) -> NavRoute:
        """`avoid`: connector kinds the route must not use (AVOIDABLE). A map of one floor
        has no connector, so every route on it already avoids them. `connectors`: the
        operators' (Connector.from_json dicts with an `id`), beside the map's own; one with
        a found connector's id replaces it."""
        s, _ = self.resolve(start, "from", pois)
        g, name = self.resolve(goal, "to", pois)
        if heading_deg is not None and not math.isfinite(heading_deg):
            raise RouteError("heading_deg must be a finite number of degrees")
        bad = sorted(set(avoid) - set(AVOIDABLE))
        if bad:
            raise RouteError(f"avoid: unknown {', '.join(bad)} (known: {', '.join(AVOIDABLE)})")
        if self.multi is not None:
            multi = self.multi
            if connectors:
                extra = [Connector.from_json({"source": "operator", **c}, self.floor_y)
                         for c in connectors]  # fmt: skip
                ids = {c.id for c in extra}
                own = [c for c in self.connectors if c.id not in ids]
                multi = MultiLevelRouter(self.multi.routers, own + extra, self.floor_y)
            return self._route_levels(multi, s, g, heading_deg, name, set(avoid))
        r = self.router.route(s, g)
        ins = make_instructions(r.plan, heading_deg, name, r.partial)
        return NavRoute(r, ins, heading_deg, name)

    def _route_levels(
        self, multi: MultiLevelRouter, s, g, heading_deg, name, avoid: set[str]
    ) -> NavRoute:
        """A route on a map of several floors: a leg on each floor it walks, joined at the
        connectors' feet by the instruction to change floor."""
        sl, gl = self.level_at(s), self.level_at(g)
        mr = multi.route(sl, s, gl, g, avoid=avoid)
        ins: list[Instruction] = []
        leg_of: list[int] = []
        legs: list[tuple[int, np.ndarray]] = []
        changes = mr.level_changes(self.floor_y)
        last = len(mr.legs) - 1
        for j, (level, r) in enumerate(mr.legs):
            legs.append((level, r.plan))
            here = make_instructions(r.plan, heading_deg if j == 0 else None,
                                     name if j == last else None, mr.partial and j == last)  # fmt: skip
            if j < last:  # its arrival is the foot of the connector: change floor there
                c = changes[j]
                end = here[-1]
                here[-1] = Instruction(c["action"], c["text"], c["distance_m"], c["position"],
                                       0.0, end.direction_deg, end.vertex, level)  # fmt: skip
            if j > 0 and here[0].action == "start":  # off the stairs or the lift
                here[0].text = f"On floor {level}: {here[0].text[0].lower()}{here[0].text[1:]}"
            for i in here:
                i.level = level
                i.position = [i.position[0], self.floor_y[level], i.position[2]]
            ins += here
            leg_of += [j] * len(here)
        path = [[p[0], p[1], p[2]] for p in mr.path]
        route = Route(path=path, length_m=mr.length_m, partial=mr.partial, reason=mr.reason)
        return NavRoute(route, ins, heading_deg, name, leg_of=leg_of, legs=legs, changes=changes, connectors=mr.connectors_used,
                        avoid_failed=mr.avoid_failed)  # fmt: skip

    def route_answer(self, nr: NavRoute) -> dict:
        out = nr.route.to_json()
        out["instructions"] = [i.to_json() for i in nr.instructions]
        if nr.avoid_failed:
            out["avoid_failed"] = True
        return out

    # ---- pictures --------------------------------------------------------------------------
    def has_image(self, nr: NavRoute, i: int) -> bool:
        if not 0 <= i < len(nr.instructions):
            return False
        return self.floors[nr.where(i)[0]].chooser is not None

    def photo_for(self, nr: NavRoute, i: int) -> int | None:
        """The photo (an index into its floor's views) of instruction i."""
        level, plan = nr.where(i)
        chooser = self.floors[level].chooser
        if chooser is None:
            return None
        if i not in nr.photos:
            ins = nr.instructions[i]
            nr.photos[i] = chooser.choose(plan, ins.vertex, ins.direction_deg, self.photo_rule)
        return nr.photos[i]

    def instruction_image(
        self, nr: NavRoute, i: int, photos: PhotoSource, max_width: int = 1024
    ) -> bytes:
        """The photo chosen for instruction i with the path from its turning point drawn
        on it (JPEG). IndexError for a bad index, KeyError when the photo is missing."""
        from PIL import Image

        if not 0 <= i < len(nr.instructions):
            raise IndexError(f"route has {len(nr.instructions)} instructions, not {i + 1}")
        v = self.photo_for(nr, i)
        if v is None:
            raise KeyError(f"no map photo shows instruction {i}")
        level, plan = nr.where(i)
        floor = self.floors[level]
        views, chooser = floor.views, floor.chooser
        assert views is not None and chooser is not None
        name = views.names[v]
        try:
            data = photos(name)
            if exif.is_heif(data):
                exif.register_heif()
            img = Image.open(io.BytesIO(data))
            img.load()
        except KeyError:
            raise
        except Exception as exc:  # a corrupt photo is reported, not fatal to the service
            raise KeyError(f"photo {name!r} cannot be read: {exc}") from None
        cam = views.camera(v)
        # Upright, as the mapper decoded it: the camera and pose below are of that frame.
        # A map built before mapping honoured the Orientation tag saw a sideways photo as
        # stored: its camera has the stored shape, and the photo is drawn as stored.
        up = exif.upright(img)
        if up.size != img.size and _shape_of(img.size, cam) and not _shape_of(up.size, cam):
            up = img
        img = up.convert("RGB")
        if img.width != cam.width and max_width >= cam.width:
            img = img.resize((cam.width, cam.height))
        if img.width > max_width:
            img = img.resize((max_width, round(img.height * max_width / img.width)))
        k = nr.instructions[i].vertex
        world = np.stack([plan[k:, 0], np.zeros(len(plan) - k), plan[k:, 1]], axis=1)
        if len(world) == 1:
            # Arrival (or the foot of the stairs): a short arrow pointing down onto it.
            world = np.array([world[0] + [0, 0.6, 0], world[0]])
        draw_path(img, cam, views.R[v], views.t[v], world,
                  hidden=lambda pts: chooser.hidden_mask(v, pts))  # fmt: skip
        return to_jpeg(img)

    def minimap(self, nr: NavRoute | None = None, level: int | None = None) -> bytes:
        """The top view of one floor (`level`; default: where the route starts, or the
        lowest) with the route's leg on it."""
        if level is None:
            level = nr.where(0)[0] if nr is not None and nr.instructions else min(self.floors)
        if level not in self.floors:
            raise KeyError(f"no level {level} in this map (levels: {self.levels})")
        floor = self.floors[level]
        plan, ends, caption = None, ("start", "goal"), None
        if nr is not None and not nr.legs:
            plan = nr.plan
        elif nr is not None:
            # The route's first leg on this floor, its ends marked where it changes floor.
            j = next((j for j, (lv, _) in enumerate(nr.legs) if lv == level), None)
            caption = f"Floor {level}"
            if j is not None:
                plan = nr.legs[j][1]
                kinds = [c["action"].split("_")[0] for c in nr.changes]
                ends = (kinds[j - 1] if j > 0 else "start",
                        kinds[j] if j < len(nr.legs) - 1 else "goal")  # fmt: skip
                if j < len(nr.legs) - 1:
                    caption += f": {nr.changes[j]['text'].lower()} at the purple mark"
                else:
                    caption += ": to the destination"
            else:
                caption += ": the route does not pass this floor"
        return render_minimap(
            floor.boundary,
            floor.walkable,
            [o for o, _ in floor.obstacles],
            plan,
            nr.heading_deg if nr is not None and ends[0] == "start" else None,
            None if plan is None else plan[1:-1],
            unknown=floor.unknown,
            ends=ends,
            caption=caption,
        )
