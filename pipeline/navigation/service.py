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

from pipeline import exif
from pipeline.navigation.instructions import Instruction, PhotoChooser, make_instructions
from pipeline.navigation.meshfile import (
    FLOORPLAN,
    NAVMESH,
    OBSTACLES_OBJ,
    POIS,
    VIEWS,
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

    @property
    def plan(self) -> np.ndarray:
        return self.route.plan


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
    ):
        self.router = router
        self._floorplan = floorplan
        self.boundary, obstacles, self.walkable = load_floorplan_geojson(floorplan)
        # Never seen by a camera: drawn on the minimap, never routed through (the walkable
        # area and so the mesh already leave it out). Empty for plans without it.
        self.unknown = load_unknown(floorplan)
        self.obstacles = obstacles
        self.views = views
        self._pois = pois
        self.version = version
        self._obstacles_obj = obstacles_obj
        self.photo_rule = photo_rule
        self.chooser = PhotoChooser(views, obstacles) if views is not None and views.names else None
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
        return cls(Router(mesh, method), floorplan, views, load_pois(root / POIS), version, obj)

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
            path.write_text(navmesh_obj(self.router.mesh))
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
    ) -> NavRoute:
        """`avoid`: connector kinds the route must not use (AVOIDABLE). A map of one floor
        has no connector, so every route on it already avoids them."""
        s, _ = self.resolve(start, "from", pois)
        g, name = self.resolve(goal, "to", pois)
        if heading_deg is not None and not math.isfinite(heading_deg):
            raise RouteError("heading_deg must be a finite number of degrees")
        bad = sorted(set(avoid) - set(AVOIDABLE))
        if bad:
            raise RouteError(f"avoid: unknown {', '.join(bad)} (known: {', '.join(AVOIDABLE)})")
        r = self.router.route(s, g)
        ins = make_instructions(r.plan, heading_deg, name, r.partial)
        return NavRoute(r, ins, heading_deg, name)

    def route_answer(self, nr: NavRoute) -> dict:
        out = nr.route.to_json()
        out["instructions"] = [i.to_json() for i in nr.instructions]
        return out

    # ---- pictures --------------------------------------------------------------------------
    def has_image(self, nr: NavRoute, i: int) -> bool:
        return self.chooser is not None and 0 <= i < len(nr.instructions)

    def photo_for(self, nr: NavRoute, i: int) -> int | None:
        if self.chooser is None:
            return None
        if i not in nr.photos:
            ins = nr.instructions[i]
            nr.photos[i] = self.chooser.choose(
                nr.plan, ins.vertex, ins.direction_deg, self.photo_rule
            )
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
        name = self.views.names[v]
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
        cam = self.views.camera(v)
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
        world = np.stack([nr.plan[k:, 0], np.zeros(len(nr.plan) - k), nr.plan[k:, 1]], axis=1)
        if len(world) == 1:
            # Arrival: mark the spot with a short arrow pointing down onto it.
            world = np.array([world[0] + [0, 0.6, 0], world[0]])
        draw_path(img, cam, self.views.R[v], self.views.t[v], world,
                  hidden=lambda pts: self.chooser.hidden_mask(v, pts))  # fmt: skip
        return to_jpeg(img)

    def minimap(self, nr: NavRoute | None = None) -> bytes:
        return render_minimap(
            self.boundary,
            self.walkable,
            [o for o, _ in self.obstacles],
            None if nr is None else nr.plan,
            None if nr is None else nr.heading_deg,
            None if nr is None else nr.plan[1:-1],
            unknown=self.unknown,
        )
